//! What an episode produced: its summary and why flow control ended.

use crate::scene::Counts;
use serde::Serialize;
use tasklevel_task::RawObservation;

/// What an episode produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeSummary {
    /// Episode index.
    pub episode: u64,
    /// Seed of the episode.
    pub seed: u64,
    /// End reward R(x4).
    pub ret: f64,
    /// Fraction of the material in the receiver at the end.
    pub poured: f64,
    /// Fraction spilled at the end.
    pub spilled: f64,
    /// Target amount used.
    pub target: f64,
    /// Simulated duration, s.
    pub duration: f64,
    /// Wall time, s (not part of determinism).
    pub wall_time: f64,
    /// Whether source + flight + receiver + spilled = total at every boundary, no
    /// sphere was lost and none sits inside a wall.
    pub particles_conserved: bool,
    /// The stage states x0..x4.
    pub states: Vec<Vec<f64>>,
    /// The actions a0, a1.
    pub actions: Vec<Vec<f64>>,
    /// Particle counts at each boundary x0..x4.
    pub counts: Vec<Counts>,
    /// Raw observations at each boundary.
    pub raw: Vec<RawObservation>,
    /// Why flow control stopped.
    pub stop_reason: StopReason,
    /// Whether the guarded descent stopped on a collision.
    pub guard_stopped: bool,
    /// Largest distance of the lip from the pouring point while tipping, m.
    pub lip_deviation: f64,
    /// Fraction spilled (as flow control counts it) when flow control decided to stop.
    pub spill_at_stop: f64,
}

impl EpisodeSummary {
    /// Everything deterministic (wall time excluded), for comparisons.
    pub fn deterministic_eq(&self, o: &Self) -> bool {
        let mut a = self.clone();
        a.wall_time = o.wall_time;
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
    /// Tipped to the maximum angle and nothing flows any more.
    Empty,
}
