//! The payload structs.

use crate::{
    MAX_ACK_SOURCES, MAX_ACTION_DIM, MAX_REWARD_PARAMS, MAX_STAGES, MAX_STATE_DIM, PROTOCOL_VERSION,
};
use iceoryx2::prelude::ZeroCopySend;

/// Common header of every payload.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tasklevel::Header")]
pub struct Header {
    /// Must equal [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// Stage index the payload is about (0 when not stage-specific).
    pub stage: u32,
    /// Per-sender sequence number, strictly increasing; how loss and duplicates show.
    pub seq: u64,
    /// Episode index.
    pub episode: u64,
    /// Simulated (or robot) time in seconds since the episode started.
    pub sim_time: f64,
    /// Identifies the sending process instance among several of the same kind.
    pub source: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

impl Header {
    /// A header of the current protocol version.
    pub fn new(source: u32, seq: u64, episode: u64, stage: u32, sim_time: f64) -> Self {
        Self {
            protocol: PROTOCOL_VERSION,
            stage,
            seq,
            episode,
            sim_time,
            source,
            reserved: 0,
        }
    }
}

impl Default for Header {
    fn default() -> Self {
        Self::new(0, 0, 0, 0, 0.0)
    }
}

/// A vector of at most `N` floats with its length.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct FixedVec<const N: usize> {
    /// Number of used entries.
    pub len: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Entries `0..len` are meaningful, the rest are zero.
    pub data: [f64; N],
}

impl<const N: usize> Default for FixedVec<N> {
    fn default() -> Self {
        Self {
            len: 0,
            reserved: 0,
            data: [0.0; N],
        }
    }
}

impl<const N: usize> FixedVec<N> {
    /// Copies `values` in; `None` when they do not fit.
    pub fn from_slice(values: &[f64]) -> Option<Self> {
        if values.len() > N {
            return None;
        }
        let mut v = Self::default();
        v.data[..values.len()].copy_from_slice(values);
        v.len = values.len() as u32;
        Some(v)
    }

    /// The used entries. Clamped to the capacity, so a bad length from a peer cannot
    /// cause a panic here (validation reports it).
    pub fn as_slice(&self) -> &[f64] {
        &self.data[..(self.len as usize).min(N)]
    }

    /// Capacity.
    pub const fn capacity() -> usize {
        N
    }
}

/// A state vector.
pub type StateVec = FixedVec<MAX_STATE_DIM>;
/// An action vector of one stage.
pub type ActionVec = FixedVec<MAX_ACTION_DIM>;

/// The observed state x_n at a stage boundary.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tasklevel::StageState")]
pub struct StageState {
    /// `header.stage` is n, the stage whose boundary was reached.
    pub header: Header,
    /// The feature vector x_n observed there.
    pub state: StateVec,
}

/// One observed sub-process: (x_n, a_n) → x_{n+1}. `header.stage` is n.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tasklevel::Transition")]
pub struct Transition {
    /// `header.stage` is n; `header.seq` is what the learner's [`Ack`] settles.
    pub header: Header,
    /// x_n, the sub-process's input state.
    pub state: StateVec,
    /// Empty for a stage without action.
    pub action: ActionVec,
    /// x_{n+1}, the state the sub-process ended in.
    pub next_state: StateVec,
}

/// Lock-step: wait for models trained on the request's sample counts.
pub const PLAN_FLAG_LOCK_STEP: u8 = 1;
/// Force an exploratory (random in bounds) answer.
pub const PLAN_FLAG_EXPLORE: u8 = 2;

/// A request for the actions of stages `header.stage..` given the observed state there.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tasklevel::PlanRequest")]
pub struct PlanRequest {
    /// `header.stage` is the first stage to plan for; `header.seq` is echoed by the
    /// response.
    pub header: Header,
    /// Observed state of stage `header.stage`.
    pub state: StateVec,
    /// Number of stages of the chain (sub-processes), for a consistency check.
    pub num_stages: u32,
    /// Bit set of `PLAN_FLAG_*`.
    pub flags: u8,
    /// The flow-control strategies the requester can carry out, bit `s` for strategy
    /// `s` ([`STRATEGY_TIP`], [`STRATEGY_SHAKE`]); 0 = tipping only.
    pub strategies: u8,
    /// Reserved, zero.
    pub reserved: [u8; 2],
    /// Per sub-process id: how many of its transitions the requester has sent so far.
    pub samples_sent: [u64; MAX_STAGES],
    /// Reward parameters (for pouring: target amount, target weight, spill weight), so a
    /// new target or weight needs no relearning.
    pub reward_params: FixedVec<MAX_REWARD_PARAMS>,
    /// How long the requester will wait, in milliseconds (lock-step waits end earlier).
    pub deadline_ms: u32,
    /// Seed for the planner's random starts and exploration of this request.
    pub seed: u32,
    /// The episode's first state x0 (its context), whatever the stage asked for: what
    /// the planner compares past episodes by.
    pub initial_state: StateVec,
}

/// Planner statistics of one answer.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tasklevel::PlannerStats")]
pub struct PlannerStats {
    /// Starting points of the optimisation (warm + random), or candidates of a search.
    pub starts: u32,
    /// Optimisation iterations after the initial evaluation (0 for the grid and random
    /// searches).
    pub iterations: u32,
    /// Candidate plans evaluated through the chain, all passes counted.
    pub evaluations: u64,
    /// Time spent optimising, microseconds.
    pub plan_time_us: u64,
    /// Time spent waiting for models (lock-step), microseconds.
    pub wait_time_us: u64,
}

/// The response was exploratory for at least one stage (random in bounds).
pub const PLAN_RESP_EXPLORATORY: u8 = 1;
/// Lock-step waiting ran out of time: models older than requested were used.
pub const PLAN_RESP_TIMED_OUT: u8 = 2;
/// The request did not fit the planner's task (dims, stage); no actions are given and
/// the reason is in the planner's log.
pub const PLAN_RESP_INVALID_REQUEST: u8 = 4;
/// The actions are a past episode's (of a matching context) replayed instead of the
/// optimised plan; `planned_return` is the plan's own prediction.
pub const PLAN_RESP_REPLAYED: u8 = 8;

/// Flow-control strategy number of tipping (a bit of [`PlanRequest::strategies`], the
/// value of [`PlanResponse::strategy`]).
pub const STRATEGY_TIP: u8 = 0;
/// Flow-control strategy number of shaking.
pub const STRATEGY_SHAKE: u8 = 1;
/// Number of flow-control strategies.
pub const NUM_STRATEGIES: usize = 2;

/// The planned actions of stages `first_stage..num_stages`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tasklevel::PlanResponse")]
pub struct PlanResponse {
    /// `header.seq` echoes the request's seq.
    pub header: Header,
    /// First stage planned for (the request's `header.stage`).
    pub first_stage: u32,
    /// Number of sub-processes of the task (the tipping branch's 4, 5 with shaking).
    pub num_stages: u32,
    /// Actions per sub-process id (empty vectors for sub-processes without action, before
    /// `first_stage`, or off the chosen branch).
    pub actions: [ActionVec; MAX_STAGES],
    /// Predicted expected return `Σ_{k>first_stage} E[R_k]` (0 for an exploratory
    /// answer).
    pub expected_return: f64,
    /// Predicted spread of the return, `Σ_{k>first_stage} std R_k` (0 for an exploratory
    /// answer).
    pub return_std: f64,
    /// The optimised plan's own predicted expected return: `expected_return` unless the
    /// answer replayed a past episode's actions ([`PLAN_RESP_REPLAYED`]); 0 when
    /// exploratory.
    pub planned_return: f64,
    /// Bit set of `PLAN_RESP_*`.
    pub flags: u8,
    /// Bit n set: sub-process n's action was exploratory.
    pub exploratory_stages: u8,
    /// The flow-control strategy of the plan ([`STRATEGY_TIP`], [`STRATEGY_SHAKE`]).
    pub strategy: u8,
    /// Bit `s` set: `branch_returns[s]` is the optimised plan's J on strategy `s`'s
    /// branch (0 for an exploratory or replayed answer).
    pub branches_planned: u8,
    /// Reserved, zero.
    pub reserved: [u8; 4],
    /// Model version (samples included) used per sub-process id, 0 when none.
    pub model_versions: [u64; MAX_STAGES],
    /// What the planner did (the optimisation's counts and time are 0 for an exploratory
    /// answer).
    pub stats: PlannerStats,
    /// Per strategy, the best plan's predicted expected return on its branch (see
    /// `branches_planned`).
    pub branch_returns: [f64; NUM_STRATEGIES],
}

impl PlanResponse {
    /// An empty answer to `req` (its episode, stage and sim time echoed, seq and source
    /// left for the bus to stamp) for a chain of `num_stages` stages.
    pub fn answering(req: &PlanRequest, num_stages: u32) -> Self {
        let h = &req.header;
        Self {
            header: Header::new(0, 0, h.episode, h.stage, h.sim_time),
            first_stage: h.stage,
            num_stages,
            ..Default::default()
        }
    }
}

/// Serialized model format carried after a [`ModelUpdate`] header.
pub const MODEL_KIND_NN: u32 = 1;
/// Locally weighted regression.
pub const MODEL_KIND_LWR: u32 = 2;

/// User header of a model update; the payload is the bincode-encoded model.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tasklevel::ModelUpdate")]
pub struct ModelUpdate {
    /// `header.stage` is the stage the model is of.
    pub header: Header,
    /// Number of samples the model was trained on.
    pub version: u64,
    /// `MODEL_KIND_*`.
    pub kind: u32,
    /// Input dimension of the model: state dimension plus action dimension of the stage.
    pub input_dim: u32,
    /// Output dimension of the model: the next state's dimension.
    pub output_dim: u32,
    /// CRC-32 (IEEE) of the payload bytes.
    pub checksum: u32,
    /// Number of payload bytes.
    pub payload_len: u64,
}

/// Progress of one sender as an [`Ack`] reports it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tasklevel::SourceAck")]
pub struct SourceAck {
    /// The sender this entry is about (its `header.source`).
    pub source: u32,
    /// 1 when this entry is used.
    pub used: u8,
    /// Reserved, zero.
    pub reserved: [u8; 3],
    /// Every transition of `source` with seq ≤ this is settled: durably stored, or
    /// rejected (and the rejection durably recorded). The sender drops what it covers.
    pub durable_seq: u64,
    /// Number of transitions of `source` stored.
    pub stored: u64,
    /// Of those, per stage (the lock-step sample counts a restarted sender resumes from).
    pub stored_per_stage: [u64; MAX_STAGES],
    /// Episode and stage of the latest transition of `source` stored (by episode, then
    /// stage; meaningful when `stored > 0`): a restarted sender that re-runs that episode
    /// does not send its stored stages again.
    pub last_episode: u64,
    /// Stage of that transition (below [`MAX_STAGES`]); see `last_episode`.
    pub last_stage: u32,
    /// Reserved, zero.
    pub reserved2: [u8; 4],
    /// Number of transitions of `source` the receiver refused (never stored, never to
    /// be re-sent).
    pub rejected: u64,
    /// Seq of the latest of those (meaningful when `rejected > 0`).
    pub last_rejected_seq: u64,
    /// Why it was refused: UTF-8, NUL-padded (cut at a character boundary).
    pub last_rejected_reason: [u8; REJECT_REASON_LEN],
}

/// Bytes of [`SourceAck::last_rejected_reason`].
pub const REJECT_REASON_LEN: usize = 96;

impl SourceAck {
    /// The reason text of the latest rejection (empty without one).
    pub fn rejected_reason(&self) -> &str {
        let end = self
            .last_rejected_reason
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(REJECT_REASON_LEN);
        std::str::from_utf8(&self.last_rejected_reason[..end]).unwrap_or("(not UTF-8)")
    }

    /// Sets the reason text, cut to fit at a character boundary.
    pub fn set_rejected_reason(&mut self, why: &str) {
        let mut end = why.len().min(REJECT_REASON_LEN);
        while !why.is_char_boundary(end) {
            end -= 1;
        }
        self.last_rejected_reason = [0; REJECT_REASON_LEN];
        self.last_rejected_reason[..end].copy_from_slice(&why.as_bytes()[..end]);
    }
}

/// The learner's acknowledgement of what it has durably stored.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tasklevel::Ack")]
pub struct Ack {
    /// Header of the learner's ack stream.
    pub header: Header,
    /// One entry per sender (at most [`MAX_ACK_SOURCES`], by source id); an entry with
    /// `used == 0` is empty. Find a sender's entry with [`Ack::for_source`].
    pub sources: [SourceAck; MAX_ACK_SOURCES],
}

impl Default for SourceAck {
    fn default() -> Self {
        Self {
            source: 0,
            used: 0,
            reserved: [0; 3],
            durable_seq: 0,
            stored: 0,
            stored_per_stage: [0; MAX_STAGES],
            last_episode: 0,
            last_stage: 0,
            reserved2: [0; 4],
            rejected: 0,
            last_rejected_seq: 0,
            last_rejected_reason: [0; REJECT_REASON_LEN],
        }
    }
}

impl Ack {
    /// The entry of `source`, if any.
    pub fn for_source(&self, source: u32) -> Option<&SourceAck> {
        self.sources
            .iter()
            .find(|s| s.used == 1 && s.source == source)
    }
}

/// End-of-episode report.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tasklevel::EpisodeSummary")]
pub struct EpisodeSummary {
    /// `header.episode` is the episode reported on.
    pub header: Header,
    /// Reward of the final state.
    pub episode_return: f64,
    /// Fraction of the material in the receiver.
    pub poured: f64,
    /// Fraction of the material spilled.
    pub spilled: f64,
    /// Simulated duration, seconds.
    pub duration: f64,
    /// Wall time of the episode, seconds.
    pub wall_time: f64,
    /// 1 when particle accounting held at every stage boundary.
    pub particles_conserved: u8,
    /// Bit n set: stage n's action was exploratory.
    pub exploratory_stages: u8,
    /// 1 when the episode was broken off (e.g. the robot disconnected): the stages it
    /// completed were sent as transitions, the rest never happened, and the amounts are
    /// what was measured when it stopped (0 when nothing was).
    pub aborted: u8,
    /// 1 when the first plan replayed a past episode's actions instead of the optimised
    /// plan (`planned_return` is the plan's own prediction).
    pub replayed: u8,
    /// The flow-control strategy that ran ([`STRATEGY_TIP`], [`STRATEGY_SHAKE`]).
    pub strategy: u8,
    /// Bit `s` set: `branch_returns[s]` holds the first plan's J on strategy `s`'s branch.
    pub branches_planned: u8,
    /// Reserved, zero.
    pub reserved: [u8; 2],
    /// Actions executed per sub-process id.
    pub actions: [ActionVec; MAX_STAGES],
    /// Planner's predicted return at the first decision stage (of the actions sent).
    pub predicted_return: f64,
    /// The optimised plan's own predicted return at the first decision stage (differs
    /// from `predicted_return` when `replayed`).
    pub planned_return: f64,
    /// Total planning time of the episode, microseconds.
    pub plan_time_us: u64,
    /// Model versions the first plan used, per stage.
    pub model_versions: [u64; MAX_STAGES],
    /// Reward parameters used: target amount, target weight, spill weight.
    pub reward_params: FixedVec<MAX_REWARD_PARAMS>,
    /// The episode's first state x0 (its context: what the planner compares past
    /// episodes by).
    pub initial_state: StateVec,
    /// Per strategy, the first plan's predicted return on its branch (see
    /// `branches_planned`).
    pub branch_returns: [f64; NUM_STRATEGIES],
}
