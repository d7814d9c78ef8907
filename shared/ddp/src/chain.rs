//! The description of a hierarchical chain: state dimensions, one stochastic model per
//! stage, optional box-bounded actions and optional rewards on states.
//!
//! Stage `n` (0 ≤ n < N) maps `[x_n; a_n] → x_{n+1}` through its model; the model input
//! is the state followed by the action (just the state at a stage without action).
//! Rewards sit on states `x_0 … x_N`.

use crate::error::DdpError;
use crate::reward::Reward;
use nalgebra::DVector;
use rand::Rng;
use std::sync::Arc;
use tasklevel_models::StochasticModel;

/// Actions of a whole chain indexed by absolute stage: `actions[n]` is `Some(a_n)` at a
/// stage with an action that is planned, `None` at a stage without action (or before
/// the stage planned from).
pub type Actions = Vec<Option<DVector<f64>>>;

/// Box bounds `lower ≤ a ≤ upper` of one stage's action (finite).
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    lower: DVector<f64>,
    upper: DVector<f64>,
}

impl Bounds {
    /// Bounds from per-dimension limits; they must be finite, of equal non-zero length
    /// and `lower ≤ upper`.
    pub fn new(lower: Vec<f64>, upper: Vec<f64>) -> Result<Self, DdpError> {
        if lower.is_empty() {
            return Err(DdpError::Invalid {
                what: "bounds",
                why: "an action needs at least one dimension".into(),
            });
        }
        if lower.len() != upper.len() {
            return Err(DdpError::Dimension {
                what: "upper bounds",
                expected: lower.len(),
                got: upper.len(),
            });
        }
        for (i, (l, u)) in lower.iter().zip(&upper).enumerate() {
            if !l.is_finite() || !u.is_finite() || l > u {
                return Err(DdpError::Invalid {
                    what: "bounds",
                    why: format!("dimension {i}: [{l}, {u}] is not a finite interval"),
                });
            }
        }
        Ok(Self {
            lower: DVector::from_vec(lower),
            upper: DVector::from_vec(upper),
        })
    }

    /// The unit box `[0, 1]^dim`.
    pub fn unit(dim: usize) -> Result<Self, DdpError> {
        Self::new(vec![0.0; dim], vec![1.0; dim])
    }

    /// Number of action dimensions.
    pub fn dim(&self) -> usize {
        self.lower.len()
    }

    /// Lower limits.
    pub fn lower(&self) -> &DVector<f64> {
        &self.lower
    }

    /// Upper limits.
    pub fn upper(&self) -> &DVector<f64> {
        &self.upper
    }

    /// The centre of the box.
    pub fn center(&self) -> DVector<f64> {
        (&self.lower + &self.upper) * 0.5
    }

    /// Clips `a` into the box in place (NaN becomes the lower limit).
    pub fn clip(&self, a: &mut [f64]) {
        for (i, v) in a.iter_mut().enumerate() {
            let (l, u) = (self.lower[i], self.upper[i]);
            *v = if v.is_nan() { l } else { v.clamp(l, u) };
        }
    }

    /// Whether `a` lies inside the box (limits included).
    pub fn contains(&self, a: &[f64]) -> bool {
        a.len() == self.dim()
            && a.iter()
                .enumerate()
                .all(|(i, v)| *v >= self.lower[i] && *v <= self.upper[i])
    }

    /// A point drawn uniformly from the box.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> DVector<f64> {
        DVector::from_fn(self.dim(), |i, _| {
            let (l, u) = (self.lower[i], self.upper[i]);
            l + (u - l) * rng.random::<f64>()
        })
    }
}

/// A hierarchical chain of sub-processes. Cheap to clone (models and rewards are shared).
#[derive(Clone)]
pub struct Chain {
    state_dims: Vec<usize>,
    models: Vec<Option<Arc<dyn StochasticModel>>>,
    actions: Vec<Option<Bounds>>,
    /// Per stage: standard deviations of how the action is carried out around the
    /// commanded one (none: exactly).
    action_noise: Vec<Option<DVector<f64>>>,
    rewards: Vec<Option<Arc<dyn Reward>>>,
}

impl std::fmt::Debug for Chain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Chain")
            .field("state_dims", &self.state_dims)
            .field(
                "models",
                &self.models.iter().map(|m| m.is_some()).collect::<Vec<_>>(),
            )
            .field("actions", &self.actions)
            .field("action_noise", &self.action_noise)
            .field(
                "rewards",
                &self.rewards.iter().map(|r| r.is_some()).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl Chain {
    /// Starts a chain with states of the given dimensions `d_0 … d_N` (N + 1 entries, so
    /// N stages).
    pub fn builder(state_dims: Vec<usize>) -> ChainBuilder {
        ChainBuilder {
            state_dims,
            models: Vec::new(),
            actions: Vec::new(),
            action_noise: Vec::new(),
            rewards: Vec::new(),
        }
    }

    /// Number of stages (transitions) N.
    pub fn n_stages(&self) -> usize {
        self.models.len()
    }

    /// Dimension of state `x_k`, `k = 0..=N`.
    pub fn state_dim(&self, k: usize) -> usize {
        self.state_dims.get(k).copied().unwrap_or(0)
    }

    /// All state dimensions.
    pub fn state_dims(&self) -> &[usize] {
        &self.state_dims
    }

    /// Action dimension of stage `n` (0 without action).
    pub fn action_dim(&self, n: usize) -> usize {
        self.action_bounds(n).map_or(0, Bounds::dim)
    }

    /// Action bounds of stage `n`, if it has an action.
    pub fn action_bounds(&self, n: usize) -> Option<&Bounds> {
        self.actions.get(n).and_then(Option::as_ref)
    }

    /// Standard deviations of how stage `n`'s action is executed around the commanded
    /// one, if it is not exact: the evaluation treats the action as `N(a, diag(sd²))`.
    pub fn action_noise(&self, n: usize) -> Option<&DVector<f64>> {
        self.action_noise.get(n).and_then(Option::as_ref)
    }

    /// Model of stage `n`, if one has been set.
    pub fn model(&self, n: usize) -> Option<&Arc<dyn StochasticModel>> {
        self.models.get(n).and_then(Option::as_ref)
    }

    /// Reward on state `x_k`, if any.
    pub fn reward(&self, k: usize) -> Option<&Arc<dyn Reward>> {
        self.rewards.get(k).and_then(Option::as_ref)
    }

    /// Replaces the model of stage `n` (e.g. a new version from the learner), checking
    /// its dimensions.
    pub fn set_model(&mut self, n: usize, model: Arc<dyn StochasticModel>) -> Result<(), DdpError> {
        self.check_stage(n)?;
        check_model(n, &self.state_dims, self.action_dim(n), model.as_ref())?;
        self.models[n] = Some(model);
        Ok(())
    }

    /// Removes the model of stage `n`.
    pub fn clear_model(&mut self, n: usize) -> Result<(), DdpError> {
        self.check_stage(n)?;
        self.models[n] = None;
        Ok(())
    }

    /// Replaces (or removes) the reward on state `x_k`.
    pub fn set_reward(
        &mut self,
        k: usize,
        reward: Option<Arc<dyn Reward>>,
    ) -> Result<(), DdpError> {
        if k > self.n_stages() {
            return Err(DdpError::StageOutOfRange {
                stage: k,
                n_stages: self.n_stages(),
            });
        }
        if let Some(r) = &reward {
            check_reward(k, self.state_dims[k], r.as_ref())?;
        }
        self.rewards[k] = reward;
        Ok(())
    }

    /// Checks that every model from `stage` on is present and predictable.
    pub fn ready_from(&self, stage: usize) -> Result<(), DdpError> {
        self.check_stage(stage)?;
        for n in stage..self.n_stages() {
            match self.model(n) {
                None => return Err(DdpError::MissingModel(n)),
                Some(m) if !m.is_predictable() => return Err(DdpError::NotPredictable(n)),
                Some(_) => {}
            }
        }
        Ok(())
    }

    /// Uniform random actions for stages `stage..N` (exploration, random starts).
    pub fn random_actions<R: Rng + ?Sized>(&self, stage: usize, rng: &mut R) -> Actions {
        (0..self.n_stages())
            .map(|n| {
                if n < stage {
                    None
                } else {
                    self.action_bounds(n).map(|b| b.sample(rng))
                }
            })
            .collect()
    }

    /// Number of planned action parameters for a plan from `stage`.
    pub fn n_action_params(&self, stage: usize) -> usize {
        (stage..self.n_stages()).map(|n| self.action_dim(n)).sum()
    }

    pub(crate) fn check_stage(&self, stage: usize) -> Result<(), DdpError> {
        if stage >= self.n_stages() {
            return Err(DdpError::StageOutOfRange {
                stage,
                n_stages: self.n_stages(),
            });
        }
        Ok(())
    }
}

fn check_model(
    n: usize,
    state_dims: &[usize],
    action_dim: usize,
    model: &dyn StochasticModel,
) -> Result<(), DdpError> {
    let expected_in = state_dims[n] + action_dim;
    if model.input_dim() != expected_in {
        return Err(DdpError::InvalidChain(format!(
            "stage {n}: model input dimension {} but state {} + action {action_dim} = {expected_in}",
            model.input_dim(),
            state_dims[n]
        )));
    }
    if model.output_dim() != state_dims[n + 1] {
        return Err(DdpError::InvalidChain(format!(
            "stage {n}: model output dimension {} but x_{} has dimension {}",
            model.output_dim(),
            n + 1,
            state_dims[n + 1]
        )));
    }
    Ok(())
}

fn check_reward(k: usize, dim: usize, reward: &dyn Reward) -> Result<(), DdpError> {
    if reward.dim() != dim {
        return Err(DdpError::InvalidChain(format!(
            "reward on x_{k} takes dimension {} but the state has {dim}",
            reward.dim()
        )));
    }
    Ok(())
}

/// Builder of a [`Chain`]; every check happens in [`build`](Self::build).
pub struct ChainBuilder {
    state_dims: Vec<usize>,
    models: Vec<(usize, Arc<dyn StochasticModel>)>,
    actions: Vec<(usize, Bounds)>,
    action_noise: Vec<(usize, Vec<f64>)>,
    rewards: Vec<(usize, Arc<dyn Reward>)>,
}

impl std::fmt::Debug for ChainBuilder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChainBuilder")
            .field("state_dims", &self.state_dims)
            .finish_non_exhaustive()
    }
}

impl ChainBuilder {
    /// Sets the model of stage `n` (input `[x_n; a_n]`, output `x_{n+1}`).
    pub fn model(mut self, n: usize, model: Arc<dyn StochasticModel>) -> Self {
        self.models.push((n, model));
        self
    }

    /// Gives stage `n` an action with these bounds.
    pub fn action(mut self, n: usize, bounds: Bounds) -> Self {
        self.actions.push((n, bounds));
        self
    }

    /// Stage `n`'s action is carried out with these standard deviations around the
    /// commanded one (e.g. a robot's positioning error): plans are judged by what they
    /// give under that spread, which keeps them off cliffs of the reward.
    pub fn action_noise(mut self, n: usize, sd: Vec<f64>) -> Self {
        self.action_noise.push((n, sd));
        self
    }

    /// Puts a reward on state `x_k`.
    pub fn reward(mut self, k: usize, reward: Arc<dyn Reward>) -> Self {
        self.rewards.push((k, reward));
        self
    }

    /// Validates and builds the chain. Models may be missing (set them later with
    /// [`Chain::set_model`]); planning then fails with [`DdpError::MissingModel`].
    pub fn build(self) -> Result<Chain, DdpError> {
        if self.state_dims.len() < 2 {
            return Err(DdpError::InvalidChain(
                "a chain needs at least two states (one stage)".into(),
            ));
        }
        if let Some(k) = self.state_dims.iter().position(|d| *d == 0) {
            return Err(DdpError::InvalidChain(format!(
                "state x_{k} has dimension 0"
            )));
        }
        let n_stages = self.state_dims.len() - 1;
        let mut chain = Chain {
            models: vec![None; n_stages],
            actions: vec![None; n_stages],
            action_noise: vec![None; n_stages],
            rewards: vec![None; n_stages + 1],
            state_dims: self.state_dims,
        };
        for (n, b) in self.actions {
            chain.check_stage(n)?;
            if chain.actions[n].is_some() {
                return Err(DdpError::InvalidChain(format!("stage {n} has two actions")));
            }
            chain.actions[n] = Some(b);
        }
        for (n, sd) in self.action_noise {
            chain.check_stage(n)?;
            let dim = chain.action_dim(n);
            if sd.len() != dim {
                return Err(DdpError::InvalidChain(format!(
                    "stage {n}: {} action noise values for an action of dimension {dim}",
                    sd.len()
                )));
            }
            if !sd.iter().all(|v| v.is_finite() && *v >= 0.0) {
                return Err(DdpError::InvalidChain(format!(
                    "stage {n}: action noise {sd:?} must be finite and >= 0"
                )));
            }
            if sd.iter().any(|v| *v > 0.0) {
                chain.action_noise[n] = Some(DVector::from_vec(sd));
            }
        }
        for (n, m) in self.models {
            chain.check_stage(n)?;
            if chain.models[n].is_some() {
                return Err(DdpError::InvalidChain(format!("stage {n} has two models")));
            }
            chain.set_model(n, m)?;
        }
        for (k, r) in self.rewards {
            if k <= n_stages && chain.rewards[k].is_some() {
                return Err(DdpError::InvalidChain(format!(
                    "state x_{k} has two rewards"
                )));
            }
            chain.set_reward(k, Some(r))?;
        }
        Ok(chain)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::linear::LinearGaussianModel;
    use crate::reward::QuadraticReward;
    use nalgebra::DMatrix;
    use rand::SeedableRng;

    fn model(din: usize, dout: usize) -> Arc<dyn StochasticModel> {
        Arc::new(
            LinearGaussianModel::new(
                DMatrix::zeros(dout, din),
                DVector::zeros(dout),
                DMatrix::zeros(dout, dout),
            )
            .unwrap(),
        )
    }

    #[test]
    fn bounds_clip_contain_sample() {
        let b = Bounds::new(vec![0.0, -1.0], vec![1.0, 1.0]).unwrap();
        let mut a = [2.0, f64::NAN];
        b.clip(&mut a);
        assert_eq!(a, [1.0, -1.0]);
        assert!(b.contains(&a) && !b.contains(&[0.5]) && !b.contains(&[0.5, 1.5]));
        assert_eq!(b.center().as_slice(), &[0.5, 0.0]);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        for _ in 0..100 {
            assert!(b.contains(b.sample(&mut rng).as_slice()));
        }
        assert!(Bounds::new(vec![], vec![]).is_err());
        assert!(Bounds::new(vec![0.0], vec![1.0, 2.0]).is_err());
    }

    #[test]
    fn builder_checks_dimensions() {
        let ok = Chain::builder(vec![2, 3, 1])
            .model(0, model(3, 3))
            .action(0, Bounds::unit(1).unwrap())
            .model(1, model(3, 1))
            .reward(
                2,
                Arc::new(QuadraticReward::target(vec![0.0], vec![1.0]).unwrap()),
            )
            .build()
            .unwrap();
        assert_eq!(ok.n_stages(), 2);
        assert_eq!((ok.action_dim(0), ok.action_dim(1)), (1, 0));
        assert_eq!(ok.n_action_params(0), 1);
        assert_eq!(ok.n_action_params(1), 0);
        assert!(ok.ready_from(0).is_ok());
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let a = ok.random_actions(0, &mut rng);
        assert!(a[0].is_some() && a[1].is_none());
        // Model input must be state + action.
        let bad = Chain::builder(vec![2, 3])
            .model(0, model(2, 3))
            .action(0, Bounds::unit(1).unwrap())
            .build();
        assert!(matches!(bad, Err(DdpError::InvalidChain(_))));
        // Output must match the next state.
        assert!(
            Chain::builder(vec![2, 3])
                .model(0, model(2, 2))
                .build()
                .is_err()
        );
        // Stage out of range, duplicates, empty chains, zero dimensions.
        assert!(
            Chain::builder(vec![2, 3])
                .action(1, Bounds::unit(1).unwrap())
                .build()
                .is_err()
        );
        assert!(
            Chain::builder(vec![2, 3])
                .model(0, model(2, 3))
                .model(0, model(2, 3))
                .build()
                .is_err()
        );
        assert!(Chain::builder(vec![2]).build().is_err());
        assert!(Chain::builder(vec![2, 0]).build().is_err());
        // Missing models are allowed until planning.
        let partial = Chain::builder(vec![2, 3]).build().unwrap();
        assert!(matches!(
            partial.ready_from(0),
            Err(DdpError::MissingModel(0))
        ));
        assert!(matches!(
            partial.ready_from(1),
            Err(DdpError::StageOutOfRange { .. })
        ));
    }
}
