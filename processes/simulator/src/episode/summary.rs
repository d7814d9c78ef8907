//! What an episode produced: its summary and why flow control ended.

use crate::scene::Counts;
use serde::Serialize;
use tasklevel_episode::EpisodeRecord;
use tasklevel_task::{RawObservation, Strategy};

/// What an episode produced: the [`EpisodeRecord`] the bus carries of it (index, return,
/// amounts, target, durations, conservation, actions; a simulated episode is never
/// aborted) and what only the simulator knows (seed, states, counts, raw observations,
/// flow control's details).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeSummary {
    /// What the bus carries of the episode (`aborted` is always false).
    pub record: EpisodeRecord,
    /// Seed of the episode.
    pub seed: u64,
    /// The stage states x0..x4.
    pub states: Vec<Vec<f64>>,
    /// Particle counts at each boundary x0..x4.
    pub counts: Vec<Counts>,
    /// Raw observations at each boundary.
    pub raw: Vec<RawObservation>,
    /// Why flow control stopped.
    pub stop_reason: StopReason,
    /// How flow control got the material out (its actions, if any, are the last of
    /// `record.actions`).
    pub strategy: Strategy,
    /// Whether the guarded descent stopped on a collision.
    pub guard_stopped: bool,
    /// Largest distance of the lip from the pouring point while tipping, m.
    pub lip_deviation: f64,
    /// Fraction spilled (as flow control counts it) when flow control decided to stop.
    pub spill_at_stop: f64,
    /// Wall time of the physics steps, s (the rest of `record.wall_time` is waiting
    /// for plans, the bus and observing).
    pub physics_time: f64,
}

impl EpisodeSummary {
    /// Everything deterministic (wall times excluded), for comparisons.
    pub fn deterministic_eq(&self, o: &Self) -> bool {
        let mut a = self.clone();
        a.record.wall_time = o.record.wall_time;
        a.physics_time = o.physics_time;
        a == *o
    }
}

/// Why flow control ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
pub enum StopReason {
    /// At least the target amount left the source.
    #[default]
    Target,
    /// The spill limit was reached.
    SpillLimit,
    /// The flow timeout passed.
    Timeout,
    /// Nothing more comes out: tipped to the maximum angle with no flow, or shaken at
    /// the shaking tilt with no grain leaving for a second.
    Empty,
}
