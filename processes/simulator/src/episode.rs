//! One episode of the pouring behaviour (the paper's Fig. 1 state machine): grasp at
//! height a0, move the lip to the pouring point a1 approaching from above, flow control,
//! settle. Observations at the stage boundaries become the stage states through
//! `tasklevel_task::features`.
//!
//! The episode talks to the outside only through [`ActionSource`] (actions at decision
//! stages) and [`TransitionSink`] (each transition and the summary), so a bus client
//! can be plugged in without touching the physics.
//!
//! Files: `episode/io.rs` (the [`ActionSource`] / [`TransitionSink`] / [`EpisodeIo`]
//! traits and [`CollectSink`]), `episode/actions.rs` ([`RandomActions`],
//! [`FixedActions`]), `episode/summary.rs` ([`EpisodeSummary`], [`StopReason`]) and
//! `episode/runner.rs` ([`run_episode`], [`run_episode_with`], [`run_episode_io`] and the
//! stage runner behind them), `episode/schedule.rs` (the flow-control strategies'
//! schedules: tipping, shaking).

mod actions;
mod io;
mod runner;
mod schedule;
mod summary;

pub use actions::{FixedActions, RandomActions};
pub use io::{ActionSource, BoxError, CollectSink, EpisodeIo, TransitionSink};
pub use runner::{
    EpisodeOptions, STAGE_LABELS, SimError, run_episode, run_episode_io, run_episode_with,
};
pub use summary::{EpisodeSummary, StopReason};
pub use tasklevel_episode::Transition;
