//! The planner's settings: the update rule of the gradient ascent, the global screen
//! and its refinement, the stopping rules.

use crate::error::DdpError;
use crate::eval::EvalConfig;
use std::time::Duration;
use tasklevel_models::Adam;

/// The update rule of the gradient ascent (all in normalised action coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepRule {
    /// Projected quasi-Newton (BFGS on the free variables) with backtracking: the first
    /// step is the normalised gradient times `initial`; a rejected trial shrinks the step
    /// by `shrink`; no step is longer than `max_step` (∞-norm).
    QuasiNewton {
        /// Length (2-norm) of the direction along the gradient: the first direction, and
        /// the fallback whenever the BFGS direction is not an ascent.
        initial: f64,
        /// Factor on the step after a rejected trial, in (0, 1).
        shrink: f64,
        /// Cap on a direction's ∞-norm.
        max_step: f64,
    },
    /// Normalised projected gradient step of per-start length `step`, multiplied by
    /// `grow` after an improvement and by `shrink` after a failure (backtracking), at
    /// most `max_step`.
    Backtracking {
        /// The first step length (2-norm).
        initial: f64,
        /// Factor on the step after an improvement (≥ 1).
        grow: f64,
        /// Factor on the step after a failed trial, in (0, 1).
        shrink: f64,
        /// Cap on the step length after growing.
        max_step: f64,
    },
    /// Adam (every step is taken; the best point seen is kept), `lr` in normalised units.
    Adam(Adam),
    /// AdaDelta as in the original code (ρ, ε), scaled by `lr` (1 is plain AdaDelta).
    AdaDelta {
        /// Decay of the running averages of g² and Δ², in [0, 1).
        rho: f64,
        /// Added to both averages in the step `√((E[Δ²] + ε) / (E[g²] + ε))·g`.
        eps: f64,
        /// Factor on every step.
        lr: f64,
    },
}

impl StepRule {
    /// The default quasi-Newton rule.
    pub fn quasi_newton() -> Self {
        Self::QuasiNewton {
            initial: 0.1,
            shrink: 0.3,
            max_step: 0.5,
        }
    }

    /// Normalised step with backtracking.
    pub fn backtracking() -> Self {
        Self::Backtracking {
            initial: 0.1,
            grow: 1.5,
            shrink: 0.5,
            max_step: 0.5,
        }
    }

    /// Adam with step 0.02 (in units of the action range).
    pub fn adam() -> Self {
        Self::Adam(Adam::with_lr(0.02))
    }

    /// The original AdaDelta (ρ 0.9, ε 1e-6).
    pub fn adadelta() -> Self {
        Self::AdaDelta {
            rho: 0.9,
            eps: 1e-6,
            lr: 1.0,
        }
    }
}

/// Planner settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DdpConfig {
    /// The objective.
    pub eval: EvalConfig,
    /// The update rule. Default: [`StepRule::quasi_newton`].
    pub step: StepRule,
    /// Starts added to the caller's warm starts: the screen's best plans, or uniform
    /// random points without a screen. Default 8.
    pub random_starts: usize,
    /// When larger than `random_starts`: screen a regular grid of at most this many
    /// plans over the action box (`⌊screening^(1/P)⌋` points per parameter, limits
    /// included) in forward batches, refine it (`refine`), and start from the best
    /// `random_starts` plans it evaluated. Default 4096.
    pub screening: usize,
    /// Starts taken from the screen are at least this far apart (∞-norm, normalised
    /// units) while enough plans allow. Default 0.02.
    pub screening_distance: f64,
    /// The beam refinement of the screen. Default: 5 levels of width 96.
    pub refine: Refinement,
    /// Iteration cap (each iteration is one batched forward and backward pass).
    /// Default 100.
    pub max_iterations: usize,
    /// A start stops when its step (∞-norm, normalised units) falls below this.
    /// Default 1e-9.
    pub step_tolerance: f64,
    /// A start stops when its projected gradient (normalised units, 2-norm) falls below
    /// this. Default 1e-12.
    pub gradient_tolerance: f64,
    /// A start stops after `patience` consecutive trials changing `J` by at most
    /// `value_tolerance · (1 + |J|)`. Default 1e-7.
    pub value_tolerance: f64,
    /// See `value_tolerance`. Default 2.
    pub patience: usize,
    /// For chains with a model that lacks exact moment gradients (the LWR): after a
    /// start's backward-pass phase stops, continue it with gradients of the full `J` by
    /// central differences of step `fd_step` (normalised units; 2P extra plans per start
    /// and iteration) until it stops again. Such a model's backward pass ignores how the
    /// predicted covariances move with the actions; near an optimum where the
    /// uncertainty terms dominate `J` its gradient can point the wrong way, and this
    /// phase finds the true local optimum. Chains whose every model has exact moment
    /// gradients ([`Evaluator::exact_gradient`](crate::Evaluator::exact_gradient)) skip
    /// it: their backward pass is the full `J`'s gradient (unless
    /// [`EvalConfig::moment_gradients`] is off). 0 disables it. Default 1e-4.
    pub fd_step: f64,
    /// Only starts whose value ranks among the best `fd_starts` when their backward
    /// phase ends enter the finite-difference phase. Default 4.
    pub fd_starts: usize,
    /// Seed of the random starts.
    pub seed: u64,
    /// Benchmark mode: every start takes a trial in every iteration, even after it
    /// has stopped (it re-evaluates its point), so the work is exactly
    /// starts × iterations. Default false.
    pub fixed_work: bool,
    /// Optional wall-time budget. Off by default: a budget makes results depend on
    /// timing, so plans are no longer reproducible from the seed.
    pub max_time: Option<Duration>,
}

impl Default for DdpConfig {
    fn default() -> Self {
        Self {
            eval: EvalConfig::default(),
            step: StepRule::quasi_newton(),
            random_starts: 8,
            screening: 4096,
            screening_distance: 0.02,
            refine: Refinement {
                levels: 5,
                width: 96,
            },
            max_iterations: 100,
            step_tolerance: 1e-9,
            gradient_tolerance: 1e-12,
            value_tolerance: 1e-7,
            patience: 2,
            fd_step: 1e-4,
            fd_starts: 4,
            seed: 0,
            fixed_work: false,
            max_time: None,
        }
    }
}

impl DdpConfig {
    /// Fixed work per plan: `starts` random starts, no screening, no finite-difference
    /// phase, and every start evaluated in each of the `iterations` iterations.
    pub fn fixed_work(mut self, starts: usize, iterations: usize) -> Self {
        self.random_starts = starts;
        self.screening = 0;
        self.refine = Refinement::none();
        self.max_iterations = iterations;
        self.step_tolerance = 0.0;
        self.gradient_tolerance = 0.0;
        self.value_tolerance = -1.0;
        self.fd_step = 0.0;
        self.fixed_work = true;
        self
    }
}

/// The beam refinement of the screen: on each of `levels` levels the step halves and
/// the `width` best plans evaluated so far get their grid neighbours at the new step
/// evaluated (the `3^P − 1` surrounding points up to 4 parameters, the `2P` along the
/// axes beyond). On learned models `J` has many narrow local maxima (hundreds on a 41³
/// grid, basins a few hundredths of the range wide), and which one a gradient ascent
/// climbs depends on where it starts to within a fraction of the screen's step; the
/// beam spends the evaluations of a dense grid only where the plans are good.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refinement {
    /// Levels (0: the starts come from the screen's grid itself; at most 30).
    pub levels: usize,
    /// Plans refined per level.
    pub width: usize,
}

impl Refinement {
    /// No refinement.
    pub fn none() -> Self {
        Self {
            levels: 0,
            width: 0,
        }
    }
}

pub(crate) fn validate(cfg: &DdpConfig) -> Result<(), DdpError> {
    let bad = |why: &str| {
        Err(DdpError::Invalid {
            what: "DDP configuration",
            why: why.into(),
        })
    };
    match cfg.step {
        StepRule::QuasiNewton {
            initial,
            shrink,
            max_step,
        } => {
            if !(initial > 0.0 && shrink > 0.0 && shrink < 1.0 && max_step > 0.0) {
                return bad("quasi-Newton needs initial > 0, 0 < shrink < 1, max_step > 0");
            }
        }
        StepRule::Backtracking {
            initial,
            grow,
            shrink,
            max_step,
        } => {
            if !(initial > 0.0 && grow >= 1.0 && shrink > 0.0 && shrink < 1.0 && max_step > 0.0) {
                return bad(
                    "backtracking needs initial > 0, grow ≥ 1, 0 < shrink < 1, max_step > 0",
                );
            }
        }
        StepRule::Adam(adam) => adam.check().or_else(&bad)?,
        StepRule::AdaDelta { rho, eps, lr } => {
            if !(lr > 0.0 && (0.0..1.0).contains(&rho) && eps > 0.0) {
                return bad("AdaDelta needs lr > 0, ρ in [0, 1), ε > 0");
            }
        }
    }
    if !(cfg.fd_step >= 0.0 && cfg.fd_step < 0.5) {
        return bad("fd_step must be in [0, 0.5)");
    }
    if cfg.refine.levels > 30 {
        return bad("the refinement has at most 30 levels");
    }
    if !(cfg.screening_distance >= 0.0 && cfg.screening_distance.is_finite()) {
        return bad("screening_distance must be finite and ≥ 0");
    }
    Ok(())
}
