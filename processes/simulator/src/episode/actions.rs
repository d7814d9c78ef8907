//! Built-in action sources for standalone runs: uniform random and fixed actions.

use super::{ActionSource, BoxError};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tasklevel_task::{ActionBounds, Strategy, SubProcess};

/// Uniform random actions in bounds and a uniform choice of strategy, seeded.
#[derive(Debug)]
pub struct RandomActions {
    rng: StdRng,
    bounds: ActionBounds,
    strategies: Vec<Strategy>,
}

impl RandomActions {
    /// A random action source that always tips.
    pub fn new(seed: u64, bounds: ActionBounds) -> Self {
        Self::with_strategies(seed, bounds, &[Strategy::Tip])
    }

    /// A random action source that draws each episode's strategy from `strategies`
    /// (tipping when it is empty). With tipping alone it draws as [`RandomActions::new`].
    pub fn with_strategies(seed: u64, bounds: ActionBounds, strategies: &[Strategy]) -> Self {
        Self {
            rng: StdRng::seed_from_u64(seed ^ 0xac71_0015),
            bounds,
            strategies: if strategies.is_empty() {
                vec![Strategy::Tip]
            } else {
                strategies.to_vec()
            },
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

    fn strategy(&mut self, _e: u64, _x2: &[f64]) -> Result<Strategy, BoxError> {
        // One strategy draws nothing, so a tipping-only run draws as it always did.
        Ok(match self.strategies.as_slice() {
            [only] => *only,
            all => all[self.rng.random_range(0..all.len())],
        })
    }
}

/// The same actions every episode.
#[derive(Debug, Clone)]
pub struct FixedActions {
    /// a0.
    pub grasp: f64,
    /// a1 = (x, z).
    pub pour: [f64; 2],
    /// The flow-control strategy.
    pub strategy: Strategy,
    /// Shaking's (amplitude m, frequency Hz), asked when the strategy is shaking.
    pub shake: [f64; 2],
}

impl ActionSource for FixedActions {
    fn actions(&mut self, _e: u64, stage: usize, _x: &[f64]) -> Result<Vec<f64>, BoxError> {
        match stage {
            0 => Ok(vec![self.grasp]),
            1 => Ok(self.pour.to_vec()),
            4 => Ok(self.shake.to_vec()),
            _ => Err(format!("stage {stage} has no action").into()),
        }
    }

    fn strategy(&mut self, _e: u64, _x2: &[f64]) -> Result<Strategy, BoxError> {
        Ok(self.strategy)
    }
}
