//! Built-in action sources for standalone runs: uniform random and fixed actions.

use super::{ActionSource, BoxError};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tasklevel_task::{ActionBounds, SubProcess};

/// Uniform random actions in bounds, seeded.
#[derive(Debug)]
pub struct RandomActions {
    rng: StdRng,
    bounds: ActionBounds,
}

impl RandomActions {
    /// A random action source.
    pub fn new(seed: u64, bounds: ActionBounds) -> Self {
        Self {
            rng: StdRng::seed_from_u64(seed ^ 0xac71_0015),
            bounds,
        }
    }
}

impl ActionSource for RandomActions {
    fn actions(&mut self, _e: u64, stage: usize, _x: &[f64]) -> Result<Vec<f64>, BoxError> {
        let sub = SubProcess::ALL
            .get(stage)
            .copied()
            .ok_or_else(|| format!("no sub-process {stage}"))?;
        let (lo, hi) = self.bounds.of(sub);
        Ok(lo
            .iter()
            .zip(&hi)
            .map(|(&l, &h)| self.rng.random_range(l..=h))
            .collect())
    }
}

/// The same actions every episode.
#[derive(Debug, Clone)]
pub struct FixedActions {
    /// a0.
    pub grasp: f64,
    /// a1 = (x, z).
    pub pour: [f64; 2],
}

impl ActionSource for FixedActions {
    fn actions(&mut self, _e: u64, stage: usize, _x: &[f64]) -> Result<Vec<f64>, BoxError> {
        match stage {
            0 => Ok(vec![self.grasp]),
            1 => Ok(self.pour.to_vec()),
            _ => Err(format!("stage {stage} has no action").into()),
        }
    }
}
