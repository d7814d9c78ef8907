//! Training schedule pieces: optimisers (AdaDelta, Adam), the training configuration with
//! its presets, and the original's stopping rule (an exponential moving average of the
//! loss whose spread is checked every `check_every` updates).

use serde::{Deserialize, Serialize};

/// Optimiser and its hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum OptimizerConfig {
    /// AdaDelta (Zeiler 2012), as in the original: ρ 0.9, ε 1e-6.
    AdaDelta {
        /// Decay of the running averages of g² and Δ², in [0, 1).
        rho: f64,
        /// Added to both averages in the step `√((E[Δ²] + ε) / (E[g²] + ε))·g` (> 0).
        eps: f64,
    },
    /// Adam (Kingma & Ba 2015) with bias correction.
    Adam(Adam),
}

/// Adam's hyper-parameters (Kingma & Ba 2015): the step is
/// `lr · m̂ / (√v̂ + eps)` with the bias-corrected averages m̂, v̂ of g and g². Shared by the
/// networks' optimiser and the planner's step rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Adam {
    /// Learning rate (> 0).
    pub lr: f64,
    /// Decay of the first-moment (mean gradient) average, in [0, 1).
    pub beta1: f64,
    /// Decay of the second-moment (mean squared gradient) average, in [0, 1).
    pub beta2: f64,
    /// Added to the root of the bias-corrected second moment (> 0).
    pub eps: f64,
}

impl Adam {
    /// The usual decays (0.9, 0.999) and ε 1e-8 with the given learning rate.
    pub fn with_lr(lr: f64) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    /// Whether the hyper-parameters are in range (NaN is not); the message says which
    /// ranges.
    pub fn check(&self) -> Result<(), &'static str> {
        let beta = 0.0..1.0;
        if self.lr > 0.0
            && beta.contains(&self.beta1)
            && beta.contains(&self.beta2)
            && self.eps > 0.0
        {
            Ok(())
        } else {
            Err("Adam needs lr > 0, beta1 and beta2 in [0, 1), eps > 0")
        }
    }
}

impl OptimizerConfig {
    /// The paper's optimiser.
    pub fn paper() -> Self {
        Self::AdaDelta {
            rho: 0.9,
            eps: 1e-6,
        }
    }

    /// Adam with the usual defaults and the given learning rate.
    pub fn adam(lr: f64) -> Self {
        Self::Adam(Adam::with_lr(lr))
    }
}

/// Per-parameter state of an optimiser; tensors are addressed by index in a fixed order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimizerState {
    /// The optimiser the state belongs to.
    pub config: OptimizerConfig,
    /// Number of steps taken (Adam's bias correction).
    pub steps: u64,
    s1: Vec<Vec<f64>>,
    s2: Vec<Vec<f64>>,
}

impl OptimizerState {
    /// Zero state for tensors of the given lengths.
    pub fn new(config: OptimizerConfig, lens: &[usize]) -> Self {
        Self {
            config,
            steps: 0,
            s1: lens.iter().map(|&n| vec![0.0; n]).collect(),
            s2: lens.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// No state at all (a model saved without it); the next training starts from
    /// [`new`](Self::new).
    pub fn empty(config: OptimizerConfig) -> Self {
        Self {
            config,
            steps: 0,
            s1: Vec::new(),
            s2: Vec::new(),
        }
    }

    /// Whether this is an [`empty`](Self::empty) state.
    pub fn is_empty(&self) -> bool {
        self.s1.is_empty() && self.s2.is_empty()
    }

    /// Whether the state fits tensors of these lengths.
    pub fn fits(&self, lens: &[usize]) -> bool {
        self.s1.len() == lens.len()
            && self.s2.len() == lens.len()
            && self.s1.iter().zip(lens).all(|(s, &n)| s.len() == n)
            && self.s2.iter().zip(lens).all(|(s, &n)| s.len() == n)
    }

    /// Starts a step (call once before the per-tensor updates).
    pub fn begin_step(&mut self) {
        self.steps += 1;
    }

    /// Updates tensor `idx` (`p -= step(g)`).
    pub fn update(&mut self, idx: usize, p: &mut [f64], g: &[f64]) {
        let (s1, s2) = (&mut self.s1[idx], &mut self.s2[idx]);
        let n = p.len().min(g.len()).min(s1.len()).min(s2.len());
        let (p, g, s1, s2) = (&mut p[..n], &g[..n], &mut s1[..n], &mut s2[..n]);
        apply(&self.config, self.steps, p, g, s1, s2);
    }
}

impl OptimizerState {
    /// Updates elements `[from, from + p.len())` of tensor `idx` only (`g` holds their
    /// gradient). Used by the fused gradient-and-update pass: with `from` a multiple of 8
    /// and every part but the last a multiple of 8 long, the vector/scalar split is the
    /// one of a whole-tensor [`update`](Self::update), so the results are bit-identical.
    pub fn update_part(&mut self, idx: usize, from: usize, p: &mut [f64], g: &[f64]) {
        let len = p.len().min(g.len());
        let (s1, s2) = (&mut self.s1[idx], &mut self.s2[idx]);
        let end = (from + len).min(s1.len()).min(s2.len());
        if from >= end {
            return;
        }
        let n = end - from;
        let (p, g) = (&mut p[..n], &g[..n]);
        let (s1, s2) = (&mut s1[from..end], &mut s2[from..end]);
        apply(&self.config, self.steps, p, g, s1, s2);
    }
}

/// One optimiser step of `config` at step `steps` on equally long slices (`p -= step(g)`,
/// `s1`, `s2` its state).
fn apply(
    config: &OptimizerConfig,
    steps: u64,
    p: &mut [f64],
    g: &[f64],
    s1: &mut [f64],
    s2: &mut [f64],
) {
    match *config {
        OptimizerConfig::AdaDelta { rho, eps } => crate::simd::adadelta(p, g, s1, s2, rho, eps),
        OptimizerConfig::Adam(adam) => {
            let (step, eps_hat) = adam_step(steps, &adam);
            crate::simd::adam(p, g, s1, s2, adam.beta1, adam.beta2, step, eps_hat);
        }
    }
}

/// Adam's bias-corrected step size and ε̂ at step `steps`.
fn adam_step(steps: u64, adam: &Adam) -> (f64, f64) {
    let t = steps.max(1) as i32;
    let c1 = 1.0 - adam.beta1.powi(t);
    let c2 = 1.0 - adam.beta2.powi(t);
    (adam.lr * c2.sqrt() / c1, adam.eps * c2.sqrt())
}

/// How one network is trained on all data (a retrain).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The optimiser of the mini-batch updates.
    pub optimizer: OptimizerConfig,
    /// Mini-batch size (clipped to the number of samples).
    pub batch_size: usize,
    /// Maximum number of mini-batch updates per retrain.
    pub max_updates: usize,
    /// The stopping rule is checked every this many updates, on their average loss.
    pub check_every: usize,
    /// Update ratio of the loss moving average.
    pub maf_alpha: f64,
    /// Stop when the moving-average standard deviation falls below this.
    pub stop_stddev: f64,
    /// Initial standard deviation of the moving average, in units of `stop_stddev`.
    pub stop_stddev_init: f64,
    /// Dropout ratio on hidden layers while training (0 disables).
    pub dropout: f64,
    /// L2 penalty λ on the weights (not the biases), in the units of the standardised
    /// loss: each update adds λ·W to the weights' gradient (0: none, the paper).
    #[serde(default)]
    pub weight_decay: f64,
}

impl TrainConfig {
    /// The original schedule: AdaDelta, batch 10, ≤ 5000 updates, check every 50,
    /// α 0.4, stop at 1e-3 (initial spread 2×), dropout 0.01.
    pub fn paper() -> Self {
        Self {
            optimizer: OptimizerConfig::paper(),
            batch_size: 10,
            max_updates: 5000,
            check_every: 50,
            maf_alpha: 0.4,
            stop_stddev: 1e-3,
            stop_stddev_init: 2.0,
            dropout: 0.01,
            weight_decay: 0.0,
        }
    }

    /// Adam (lr 1e-3) with the paper's batch, limits and stopping rule.
    pub fn adam() -> Self {
        Self {
            optimizer: OptimizerConfig::adam(1e-3),
            ..Self::paper()
        }
    }

    /// A fast schedule for small nets and system tests: Adam lr 3e-3, ≤ 600 updates,
    /// tighter stop, no dropout.
    pub fn fast() -> Self {
        Self {
            optimizer: OptimizerConfig::adam(3e-3),
            batch_size: 10,
            max_updates: 600,
            check_every: 50,
            maf_alpha: 0.4,
            stop_stddev: 1e-4,
            stop_stddev_init: 2.0,
            dropout: 0.0,
            weight_decay: 0.0,
        }
    }

    /// Checks the values are usable.
    pub fn validate(&self) -> Result<(), String> {
        if self.batch_size == 0 {
            return Err("batch_size must be > 0".into());
        }
        if self.check_every == 0 {
            return Err("check_every must be > 0".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout {} not in [0, 1)", self.dropout));
        }
        if !(self.maf_alpha > 0.0 && self.maf_alpha <= 1.0) {
            return Err(format!("maf_alpha {} not in (0, 1]", self.maf_alpha));
        }
        match self.optimizer {
            OptimizerConfig::AdaDelta { rho, eps } => {
                if !(0.0..1.0).contains(&rho)
                    || eps.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
                {
                    return Err("AdaDelta needs rho in [0,1) and eps > 0".into());
                }
            }
            OptimizerConfig::Adam(adam) => adam.check()?,
        }
        Ok(())
    }
}

/// The original's `TExpMovingAverage1`: moving mean and mean square of the loss.
#[derive(Debug, Clone, PartialEq)]
pub struct LossMaf {
    alpha: f64,
    init_sd: f64,
    mean: Option<f64>,
    sq_mean: f64,
}

impl LossMaf {
    /// An average that has seen nothing; `alpha` is the weight of each new value, in
    /// (0, 1], and `init_sd` the spread it starts from: the standard deviation reported
    /// before and right after the first value.
    pub fn new(alpha: f64, init_sd: f64) -> Self {
        Self {
            alpha,
            init_sd,
            mean: None,
            sq_mean: 0.0,
        }
    }

    /// Feeds one loss value: the first one sets the mean, later ones move it by `alpha`.
    pub fn update(&mut self, value: f64) {
        match self.mean {
            None => {
                self.mean = Some(value);
                self.sq_mean = self.init_sd * self.init_sd + value * value;
            }
            Some(m) => {
                self.mean = Some(self.alpha * value + (1.0 - self.alpha) * m);
                self.sq_mean = self.alpha * value * value + (1.0 - self.alpha) * self.sq_mean;
            }
        }
    }

    /// The moving mean (NaN before the first value).
    pub fn mean(&self) -> f64 {
        self.mean.unwrap_or(f64::NAN)
    }

    /// The moving standard deviation, `√(E[v²] − E[v]²)` (`init_sd` until a second
    /// value arrives); the stopping rule compares it with `stop_stddev`.
    pub fn stddev(&self) -> f64 {
        match self.mean {
            None => self.init_sd,
            Some(m) => (self.sq_mean - m * m).max(0.0).sqrt(),
        }
    }
}

/// What one retrain of one network did.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct NetTrainStats {
    /// Mini-batch updates performed.
    pub updates: usize,
    /// Moving-average loss at the end.
    pub loss: f64,
    /// Whether the stopping rule fired before `max_updates`.
    pub converged: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maf_matches_original_definition() {
        let mut m = LossMaf::new(0.4, 2e-3);
        assert_eq!(m.stddev(), 2e-3);
        m.update(1.0);
        assert!((m.stddev() - 2e-3).abs() < 1e-12);
        m.update(1.0);
        // mean stays 1, sq_mean = 0.4 + 0.6 (4e-6 + 1) → sd = sqrt(0.6·4e-6)
        assert!((m.stddev() - (0.6f64 * 4e-6).sqrt()).abs() < 1e-9);
    }

    #[test]
    fn adam_and_adadelta_minimise_a_quadratic() {
        for cfg in [OptimizerConfig::paper(), OptimizerConfig::adam(0.05)] {
            let mut st = OptimizerState::new(cfg, &[2]);
            let mut p = vec![3.0, -2.0];
            for _ in 0..5000 {
                let g = vec![2.0 * p[0], 2.0 * p[1]];
                st.begin_step();
                st.update(0, &mut p, &g);
            }
            assert!(p[0].abs() < 0.05 && p[1].abs() < 0.05, "{cfg:?}: {p:?}");
        }
    }
}
