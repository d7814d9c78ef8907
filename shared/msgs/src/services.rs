//! Service names and their quality-of-service settings, in one place so every process
//! opens a service with the same settings.

/// Transitions from simulator/bridge to learner.
pub const TRANSITIONS: &str = "tasklevel/transitions";
/// Acks from learner to the senders of transitions.
pub const ACKS: &str = "tasklevel/acks";
/// Plan request → response.
pub const PLANS: &str = "tasklevel/plans";
/// Observed stage states (monitoring).
pub const STAGE_STATES: &str = "tasklevel/stage-states";
/// Episode summaries.
pub const EPISODES: &str = "tasklevel/episodes";
/// Prefix of the per-stage model services: `tasklevel/models/<stage>`.
pub const MODELS_PREFIX: &str = "tasklevel/models";

/// Name of the model service of `stage`.
pub fn model_service(stage: usize) -> String {
    format!("{MODELS_PREFIX}/{stage}")
}

/// Buffer of a subscriber of a lossless stream (transitions): the publisher blocks when
/// it is full instead of dropping.
pub const LOSSLESS_BUFFER: usize = 256;
/// Buffer of a subscriber of a latest-value stream (acks, episodes, states).
pub const LATEST_BUFFER: usize = 64;
/// History kept for late subscribers of latest-value streams (acks, models).
pub const LATEST_HISTORY: usize = 1;
/// History kept for late subscribers of replaying lossless streams (episode summaries):
/// a restarted planner gets the summaries sent while it was down.
pub const REPLAY_HISTORY: usize = 8;
/// Max publishers/subscribers/nodes per service (room for restarts and monitors).
pub const MAX_PORTS: usize = 16;
