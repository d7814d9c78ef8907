//! The stochastic DDP planner: multi-start projected gradient ascent over the actions
//! of the remaining stages, every start one column of a single model batch
//! (DESIGN §3.4).
//!
//! Actions are optimised in normalised coordinates `u = (a − lower)/(upper − lower)`
//! in `[0, 1]`, so that step sizes and tolerances do not depend on action units. Each
//! iteration evaluates one trial point per active start (one batched forward pass with
//! tape and one batched backward pass) and lets each start accept or reject its trial.

use crate::chain::{Actions, Chain};
use crate::error::DdpError;
use crate::eval::{BatchEvaluation, EvalConfig, Evaluator};
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand::rngs::StdRng;
use std::time::{Duration, Instant};

/// The update rule of the gradient ascent (all in normalised action coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepRule {
    /// Projected quasi-Newton (BFGS on the free variables) with backtracking: the first
    /// step is the normalised gradient times `initial`; a rejected trial shrinks the step
    /// by `shrink`; no step is longer than `max_step` (∞-norm).
    QuasiNewton {
        initial: f64,
        shrink: f64,
        max_step: f64,
    },
    /// Normalised projected gradient step of per-start length `step`, multiplied by
    /// `grow` after an improvement and by `shrink` after a failure (backtracking), at
    /// most `max_step`.
    Backtracking {
        initial: f64,
        grow: f64,
        shrink: f64,
        max_step: f64,
    },
    /// Adam (every step is taken; the best point seen is kept).
    Adam {
        lr: f64,
        beta1: f64,
        beta2: f64,
        eps: f64,
    },
    /// AdaDelta as in the original code (ρ, ε), scaled by `lr` (1 is plain AdaDelta).
    AdaDelta { rho: f64, eps: f64, lr: f64 },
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
        Self::Adam {
            lr: 0.02,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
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
    /// Uniform random starts added to the caller's warm starts. Default 16.
    pub random_starts: usize,
    /// When larger than `random_starts`: draw this many uniform candidates, evaluate
    /// them in one forward batch and start from the best `random_starts` of them.
    /// Default 128.
    pub screening: usize,
    /// Screened starts are kept at least this far apart (∞-norm in normalised units)
    /// while enough candidates allow. Default 0.1.
    pub screening_distance: f64,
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
    /// After a start's backward-pass phase stops, continue it with gradients of the
    /// full `J` by central differences of step `fd_step` (normalised units; 2P extra
    /// plans per start and iteration) until it stops again. The backward pass ignores
    /// how the predicted covariances move with the actions (the model interface has
    /// vector-Jacobian products of the mean only); near an optimum where the
    /// uncertainty terms dominate `J` its gradient can point the wrong way, and this
    /// phase finds the true local optimum. 0 disables it. Default 1e-4.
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
            random_starts: 16,
            screening: 128,
            screening_distance: 0.1,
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
        self.max_iterations = iterations;
        self.step_tolerance = 0.0;
        self.gradient_tolerance = 0.0;
        self.value_tolerance = -1.0;
        self.fd_step = 0.0;
        self.fixed_work = true;
        self
    }
}

/// The predicted distribution of one state under a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct StateDistribution {
    /// `E[x_k]`.
    pub mean: DVector<f64>,
    /// `Cov[x_k]` as predicted (full).
    pub cov: DMatrix<f64>,
    /// `E[R_k]` (0 without reward and at the observed state).
    pub reward_mean: f64,
    /// `std R_k`.
    pub reward_std: f64,
}

/// What a planner did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlanStats {
    /// Number of starting points (warm + random) or candidates of a search.
    pub starts: usize,
    /// Optimisation iterations after the initial evaluation (each: one batch with
    /// backward pass for the gradient-phase trials, one forward-only batch for
    /// finite-difference points).
    pub iterations: usize,
    /// Plans evaluated (columns through the chain, all passes counted).
    pub evaluations: usize,
    /// Batched passes through the chain.
    pub batches: usize,
    /// Starts that stopped on a tolerance before the iteration cap.
    pub converged: usize,
    /// Index of the start the plan came from (warm starts first).
    pub best_start: usize,
    /// Wall time.
    pub wall_time: Duration,
}

/// A plan for stages `stage..N` with its predicted outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The stage planned from.
    pub stage: usize,
    /// Actions by absolute stage (`None` before `stage` and at stages without action).
    pub actions: Actions,
    /// Predicted states `x_stage … x_N` (`states[k − stage]`; the first is the observed
    /// state).
    pub states: Vec<StateDistribution>,
    /// `J = expected_return + κ·spread`.
    pub value: f64,
    /// `Σ_{k>stage} E[R_k]`.
    pub expected_return: f64,
    /// `Σ_{k>stage} std R_k`.
    pub spread: f64,
    /// Statistics.
    pub stats: PlanStats,
}

impl Plan {
    /// The planned action of stage `n`.
    pub fn action(&self, n: usize) -> Option<&DVector<f64>> {
        self.actions.get(n).and_then(Option::as_ref)
    }

    /// The predicted distribution of state `x_k` (`k ≥ stage`).
    pub fn state(&self, k: usize) -> Option<&StateDistribution> {
        k.checked_sub(self.stage).and_then(|i| self.states.get(i))
    }
}

/// Builds a [`Plan`] from one column of an evaluation.
pub(crate) fn plan_from_column(
    evaluator: &Evaluator<'_>,
    params: &DMatrix<f64>,
    eval: &BatchEvaluation,
    col: usize,
    stats: PlanStats,
) -> Result<Plan, DdpError> {
    let value = eval.value.get(col).copied().unwrap_or(f64::NEG_INFINITY);
    if !value.is_finite() {
        return Err(DdpError::Numerical(
            "no plan with a finite predicted value".into(),
        ));
    }
    let p: Vec<f64> = params.column(col).iter().copied().collect();
    let states = eval
        .states
        .iter()
        .map(|s| StateDistribution {
            mean: s.mean.column(col).into_owned(),
            cov: s.cov[col].clone(),
            reward_mean: s.reward_mean[col],
            reward_std: s.reward_std[col],
        })
        .collect();
    Ok(Plan {
        stage: evaluator.stage(),
        actions: evaluator.unpack(&p),
        states,
        value,
        expected_return: eval.expected_return[col],
        spread: eval.spread[col],
        stats,
    })
}

/// Evaluates one parameter vector and builds its plan.
pub(crate) fn finish_plan(
    evaluator: &Evaluator<'_>,
    params: &DVector<f64>,
    mut stats: PlanStats,
    started: Instant,
) -> Result<Plan, DdpError> {
    let m = DMatrix::from_column_slice(params.len(), 1, params.as_slice());
    let eval = evaluator.evaluate(&m)?;
    stats.evaluations += 1;
    stats.batches += 1;
    stats.wall_time = started.elapsed();
    plan_from_column(evaluator, &m, &eval, 0, stats)
}

/// Warm starts (clipped into the bounds; missing actions drawn at random) followed by
/// `random` uniform starts, as a `P × S` matrix.
pub(crate) fn initial_points(
    evaluator: &Evaluator<'_>,
    warm: &[Actions],
    random: usize,
    rng: &mut StdRng,
) -> Result<DMatrix<f64>, DdpError> {
    let chain = evaluator.chain();
    let p = evaluator.n_params();
    let mut cols = Vec::with_capacity(warm.len() + random);
    for w in warm {
        let mut filled = chain.random_actions(evaluator.stage(), rng);
        for b in evaluator.blocks() {
            if let Some(Some(a)) = w.get(b.stage) {
                if a.len() != b.dim {
                    return Err(DdpError::Dimension {
                        what: "warm-start action",
                        expected: b.dim,
                        got: a.len(),
                    });
                }
                if !a.iter().all(|v| v.is_finite()) {
                    return Err(DdpError::Invalid {
                        what: "warm-start action",
                        why: "non-finite value".into(),
                    });
                }
                let mut a = a.clone();
                if let Some(bounds) = chain.action_bounds(b.stage) {
                    bounds.clip(a.as_mut_slice());
                }
                filled[b.stage] = Some(a);
            }
        }
        cols.push(evaluator.pack(&filled)?);
    }
    for _ in 0..random {
        cols.push(evaluator.pack(&chain.random_actions(evaluator.stage(), rng))?);
    }
    if cols.is_empty() {
        return Err(DdpError::Invalid {
            what: "starts",
            why: "no warm start and no random start".into(),
        });
    }
    Ok(DMatrix::from_fn(p, cols.len(), |i, j| cols[j][i]))
}

/// Per-start optimiser state (normalised coordinates).
#[derive(Debug, Clone)]
struct Start {
    u: DVector<f64>,
    j: f64,
    g: DVector<f64>,
    best_u: DVector<f64>,
    best_j: f64,
    step: f64,
    active: bool,
    converged: bool,
    stall: usize,
    // Adam / AdaDelta accumulators.
    m: DVector<f64>,
    v: DVector<f64>,
    t: i32,
    // Quasi-Newton state.
    h: Option<DMatrix<f64>>,
    dir: Option<DVector<f64>>,
    reset: bool,
    // Finite-difference phase (gradient of the full J by central differences).
    fd: bool,
    needs_grad: bool,
}

/// Stochastic DDP: multi-start projected gradient ascent with batched evaluation.
#[derive(Debug, Clone, Default)]
pub struct DdpPlanner {
    config: DdpConfig,
}

impl DdpPlanner {
    /// A planner with these settings.
    pub fn new(config: DdpConfig) -> Self {
        Self { config }
    }

    /// The settings.
    pub fn config(&self) -> &DdpConfig {
        &self.config
    }

    /// Plans the actions of stages `stage..N` from the observed `x` (the state
    /// `x_stage`), starting from the caller's `warm_starts` (e.g. the best past
    /// episodes' actions, indexed by absolute stage) and `random_starts` uniform ones.
    pub fn plan(
        &self,
        chain: &Chain,
        stage: usize,
        x: &[f64],
        warm_starts: &[Actions],
    ) -> Result<Plan, DdpError> {
        let evaluator = Evaluator::new(chain, stage, x, self.config.eval)?;
        self.plan_with(&evaluator, warm_starts)
    }

    /// Re-plans at the stage reached, from its observed state, warm-started from the
    /// `previous` plan (its actions for the remaining stages) and any `extra` starts.
    pub fn replan(
        &self,
        chain: &Chain,
        stage: usize,
        x: &[f64],
        previous: &Plan,
        extra: &[Actions],
    ) -> Result<Plan, DdpError> {
        if previous.stage > stage {
            return Err(DdpError::Invalid {
                what: "previous plan",
                why: format!(
                    "it starts at stage {} after the stage reached {stage}",
                    previous.stage
                ),
            });
        }
        let mut warm = Vec::with_capacity(extra.len() + 1);
        warm.push(previous.actions.clone());
        warm.extend_from_slice(extra);
        self.plan(chain, stage, x, &warm)
    }

    /// Plans with a prepared evaluator (e.g. one with an uncertain observed state).
    pub fn plan_with(
        &self,
        evaluator: &Evaluator<'_>,
        warm_starts: &[Actions],
    ) -> Result<Plan, DdpError> {
        let started = Instant::now();
        let cfg = &self.config;
        validate(cfg)?;
        let mut rng = StdRng::seed_from_u64(cfg.seed);
        let p = evaluator.n_params();
        let mut stats = PlanStats::default();
        if p == 0 {
            stats.starts = 1;
            return finish_plan(evaluator, &DVector::zeros(0), stats, started);
        }
        let init = if cfg.screening > cfg.random_starts {
            // Draw `screening` uniform candidates, evaluate them in one forward batch and
            // keep the best `random_starts` (after the warm starts).
            let pool = initial_points(evaluator, &[], cfg.screening, &mut rng)?;
            let eval = evaluator.evaluate(&pool)?;
            stats.evaluations += pool.ncols();
            stats.batches += 1;
            let mut ranked: Vec<usize> = (0..pool.ncols()).collect();
            ranked.sort_by(|a, b| eval.value[*b].total_cmp(&eval.value[*a]));
            // Greedy selection in order of value, skipping candidates closer than
            // `screening_distance` (∞-norm, normalised units) to one already chosen, so
            // the starts cover several basins; fill up with the best skipped ones.
            let (lo, hi) = evaluator.param_bounds();
            let dist = |a: usize, b: usize| {
                (0..p)
                    .map(|i| {
                        let w = hi[i] - lo[i];
                        if w > 0.0 {
                            (pool[(i, a)] - pool[(i, b)]).abs() / w
                        } else {
                            0.0
                        }
                    })
                    .fold(0.0, f64::max)
            };
            let mut order: Vec<usize> = Vec::with_capacity(cfg.random_starts);
            let mut skipped = Vec::new();
            for &c in &ranked {
                if order.len() == cfg.random_starts {
                    break;
                }
                if order.iter().all(|&o| dist(o, c) >= cfg.screening_distance) {
                    order.push(c);
                } else {
                    skipped.push(c);
                }
            }
            for c in skipped {
                if order.len() == cfg.random_starts {
                    break;
                }
                order.push(c);
            }
            let warm = if warm_starts.is_empty() {
                DMatrix::zeros(p, 0)
            } else {
                initial_points(evaluator, warm_starts, 0, &mut rng)?
            };
            let nw = warm.ncols();
            DMatrix::from_fn(p, nw + cfg.random_starts, |i, j| {
                if j < nw {
                    warm[(i, j)]
                } else {
                    pool[(i, order[j - nw])]
                }
            })
        } else {
            initial_points(evaluator, warm_starts, cfg.random_starts, &mut rng)?
        };
        if init.ncols() == 0 {
            return Err(DdpError::Invalid {
                what: "starts",
                why: "no warm start and no random start".into(),
            });
        }
        let n_starts = init.ncols();
        stats.starts = n_starts;
        let (lo, hi) = evaluator.param_bounds();
        let width = &hi - &lo;
        let to_params = |us: &[&DVector<f64>]| {
            DMatrix::from_fn(p, us.len(), |i, j| {
                (lo[i] + width[i] * us[j][i]).clamp(lo[i], hi[i])
            })
        };
        let to_unit_grad =
            |g: &DMatrix<f64>, j: usize| DVector::from_fn(p, |i, _| g[(i, j)] * width[i]);

        let u0: Vec<DVector<f64>> = (0..n_starts)
            .map(|j| {
                DVector::from_fn(p, |i, _| {
                    if width[i] > 0.0 {
                        ((init[(i, j)] - lo[i]) / width[i]).clamp(0.0, 1.0)
                    } else {
                        0.0
                    }
                })
            })
            .collect();
        let params0 = to_params(&u0.iter().collect::<Vec<_>>());
        let (eval0, grad0) = evaluator.evaluate_with_gradient(&params0)?;
        stats.evaluations += n_starts;
        stats.batches += 1;
        if eval0.value.iter().all(|v| !v.is_finite()) {
            return Err(DdpError::Numerical(
                "every starting plan has a non-finite predicted value".into(),
            ));
        }
        let initial_step = match cfg.step {
            StepRule::QuasiNewton { initial, .. } | StepRule::Backtracking { initial, .. } => {
                initial
            }
            StepRule::Adam { lr, .. } | StepRule::AdaDelta { lr, .. } => lr,
        };
        let mut starts: Vec<Start> = u0
            .into_iter()
            .enumerate()
            .map(|(j, u)| {
                let jv = eval0.value[j];
                Start {
                    g: to_unit_grad(&grad0, j),
                    best_u: u.clone(),
                    best_j: jv,
                    u,
                    j: jv,
                    step: initial_step,
                    active: jv.is_finite(),
                    converged: false,
                    stall: 0,
                    m: DVector::zeros(p),
                    v: DVector::zeros(p),
                    t: 0,
                    h: None,
                    dir: None,
                    reset: false,
                    fd: false,
                    needs_grad: false,
                }
            })
            .collect();

        for _ in 0..cfg.max_iterations {
            if let Some(budget) = cfg.max_time
                && started.elapsed() >= budget
            {
                break;
            }
            // (start, first column, number of columns) of this iteration's trials. A
            // start in its finite-difference phase adds the 2P neighbours of its trial
            // (or only those of its current point when it still needs a gradient there).
            let mut owners: Vec<(usize, usize, usize)> = Vec::new();
            let mut trials: Vec<DVector<f64>> = Vec::new();
            let best_js: Vec<f64> = starts.iter().map(|s| s.best_j).collect();
            for (idx, st) in starts.iter_mut().enumerate() {
                if !st.active {
                    continue;
                }
                let first = trials.len();
                if st.fd && st.needs_grad {
                    trials.extend(
                        fd_points(&st.u, cfg.fd_step, &width)
                            .into_iter()
                            .map(|(p, _)| p),
                    );
                } else {
                    match propose(st, cfg, &width) {
                        Some(u) => {
                            if st.fd {
                                let nb = fd_points(&u, cfg.fd_step, &width);
                                trials.push(u);
                                trials.extend(nb.into_iter().map(|(p, _)| p));
                            } else {
                                trials.push(u);
                            }
                        }
                        None => {
                            let rank = best_js.iter().filter(|b| **b > st.best_j).count();
                            finish_start(st, cfg, rank);
                            if st.active {
                                trials.extend(
                                    fd_points(&st.u, cfg.fd_step, &width)
                                        .into_iter()
                                        .map(|(p, _)| p),
                                );
                            }
                        }
                    }
                }
                if trials.len() > first {
                    owners.push((idx, first, trials.len() - first));
                } else if st.active && st.fd && st.needs_grad {
                    // No free dimension to difference: nothing left to do.
                    st.active = false;
                    st.converged = true;
                }
            }
            if cfg.fixed_work {
                for (idx, st) in starts.iter().enumerate() {
                    if !owners.iter().any(|o| o.0 == idx) {
                        owners.push((idx, trials.len(), 1));
                        trials.push(st.u.clone());
                    }
                }
            }
            if trials.is_empty() {
                break;
            }
            // Columns whose backward-pass gradient is used go through one batch with tape
            // and backward pass; finite-difference columns through a forward-only batch.
            let mut needs_backward = vec![false; trials.len()];
            for &(idx, first, _) in &owners {
                if !starts[idx].fd || !starts[idx].active {
                    needs_backward[first] = true;
                }
            }
            let (bw, fw): (Vec<usize>, Vec<usize>) =
                (0..trials.len()).partition(|c| needs_backward[*c]);
            let mut values = vec![f64::NEG_INFINITY; trials.len()];
            let mut grad_col = vec![usize::MAX; trials.len()];
            let mut grad = DMatrix::zeros(p, 0);
            if !bw.is_empty() {
                let params = to_params(&bw.iter().map(|c| &trials[*c]).collect::<Vec<_>>());
                let (eval, g) = evaluator.evaluate_with_gradient(&params)?;
                for (k, c) in bw.iter().enumerate() {
                    values[*c] = eval.value[k];
                    grad_col[*c] = k;
                }
                grad = g;
                stats.batches += 1;
            }
            if !fw.is_empty() {
                let params = to_params(&fw.iter().map(|c| &trials[*c]).collect::<Vec<_>>());
                let eval = evaluator.evaluate(&params)?;
                for (k, c) in fw.iter().enumerate() {
                    values[*c] = eval.value[k];
                }
                stats.batches += 1;
            }
            stats.evaluations += trials.len();
            stats.iterations += 1;
            let best_js: Vec<f64> = starts.iter().map(|s| s.best_j).collect();
            for (idx, first, count) in owners {
                let st = &mut starts[idx];
                if !st.active {
                    // A stopped start re-evaluated for fixed work.
                    continue;
                }
                if st.fd && st.needs_grad {
                    st.g = fd_gradient(
                        &st.u,
                        cfg.fd_step,
                        &width,
                        &values[first..first + count],
                        st.j,
                    );
                    st.needs_grad = false;
                    continue;
                }
                let (u_new, j_new) = (trials[first].clone(), values[first]);
                let g_new = if st.fd {
                    fd_gradient(
                        &u_new,
                        cfg.fd_step,
                        &width,
                        &values[first + 1..first + count],
                        j_new,
                    )
                } else {
                    to_unit_grad(&grad, grad_col[first])
                };
                update(st, cfg, u_new, j_new, g_new);
                if !st.active && st.converged {
                    let rank = best_js.iter().filter(|b| **b > st.best_j).count();
                    finish_start(st, cfg, rank);
                }
            }
        }

        stats.converged = starts.iter().filter(|s| s.converged).count();
        let mut best = 0;
        for (i, s) in starts.iter().enumerate() {
            if s.best_j > starts[best].best_j {
                best = i;
            }
        }
        stats.best_start = best;
        let params = to_params(&[&starts[best].best_u]);
        let best_params = params.column(0).into_owned();
        finish_plan(evaluator, &best_params, stats, started)
    }
}

fn validate(cfg: &DdpConfig) -> Result<(), DdpError> {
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
        StepRule::Adam {
            lr,
            beta1,
            beta2,
            eps,
        } => {
            if !(lr > 0.0
                && (0.0..1.0).contains(&beta1)
                && (0.0..1.0).contains(&beta2)
                && eps > 0.0)
            {
                return bad("Adam needs lr > 0, β in [0, 1), ε > 0");
            }
        }
        StepRule::AdaDelta { rho, eps, lr } => {
            if !(lr > 0.0 && (0.0..1.0).contains(&rho) && eps > 0.0) {
                return bad("AdaDelta needs lr > 0, ρ in [0, 1), ε > 0");
            }
        }
    }
    if !(cfg.fd_step >= 0.0 && cfg.fd_step < 0.5) {
        return bad("fd_step must be in [0, 0.5)");
    }
    Ok(())
}

/// Ends a start's backward-pass phase: into the finite-difference phase if enabled,
/// else stopped.
fn finish_start(st: &mut Start, cfg: &DdpConfig, rank: usize) {
    if cfg.fd_step > 0.0 && !st.fd && rank < cfg.fd_starts {
        st.fd = true;
        st.needs_grad = true;
        st.active = true;
        st.converged = false;
        st.h = None;
        st.dir = None;
        st.reset = false;
        st.stall = 0;
        st.step = match cfg.step {
            StepRule::QuasiNewton { .. } => 1.0,
            StepRule::Backtracking { initial, .. } => initial,
            StepRule::Adam { lr, .. } | StepRule::AdaDelta { lr, .. } => lr,
        };
    } else {
        st.active = false;
        st.converged = true;
    }
}

/// The central-difference neighbours `u ± h·e_i` (clipped into the box) of the free
/// dimensions, with the dimension of each.
fn fd_points(u: &DVector<f64>, h: f64, width: &DVector<f64>) -> Vec<(DVector<f64>, usize)> {
    let mut out = Vec::with_capacity(2 * u.len());
    for i in 0..u.len() {
        if width[i] <= 0.0 {
            continue;
        }
        for sign in [1.0, -1.0] {
            let mut p = u.clone();
            p[i] = (p[i] + sign * h).clamp(0.0, 1.0);
            out.push((p, i));
        }
    }
    out
}

/// The gradient from the values at [`fd_points`] (one-sided at a bound).
fn fd_gradient(
    u: &DVector<f64>,
    h: f64,
    width: &DVector<f64>,
    values: &[f64],
    j: f64,
) -> DVector<f64> {
    let mut g = DVector::zeros(u.len());
    let mut k = 0;
    for i in 0..u.len() {
        if width[i] <= 0.0 {
            continue;
        }
        let (Some(vp), Some(vm)) = (values.get(k), values.get(k + 1)) else {
            break;
        };
        k += 2;
        let up = (u[i] + h).clamp(0.0, 1.0);
        let um = (u[i] - h).clamp(0.0, 1.0);
        let (vp, vm) = (
            if up == u[i] { j } else { *vp },
            if um == u[i] { j } else { *vm },
        );
        if up > um && vp.is_finite() && vm.is_finite() {
            g[i] = (vp - vm) / (up - um);
        }
    }
    g
}

/// The gradient with the components that push out of the box at an active bound
/// removed.
fn projected(u: &DVector<f64>, g: &DVector<f64>, width: &DVector<f64>) -> DVector<f64> {
    DVector::from_fn(u.len(), |i, _| {
        let gi = g[i];
        if width[i] <= 0.0 || (u[i] <= 0.0 && gi < 0.0) || (u[i] >= 1.0 && gi > 0.0) {
            0.0
        } else {
            gi
        }
    })
}

fn clip_unit(u: &mut DVector<f64>, width: &DVector<f64>) {
    for (i, v) in u.iter_mut().enumerate() {
        *v = if width[i] > 0.0 {
            v.clamp(0.0, 1.0)
        } else {
            0.0
        };
    }
}

/// The trial point of an active start, or `None` when it has converged.
fn propose(st: &mut Start, cfg: &DdpConfig, width: &DVector<f64>) -> Option<DVector<f64>> {
    let pg = projected(&st.u, &st.g, width);
    let pg_norm = pg.norm();
    if pg_norm <= cfg.gradient_tolerance || !pg_norm.is_finite() {
        return None;
    }
    let mut u = match cfg.step {
        StepRule::Backtracking { .. } => {
            if st.step <= cfg.step_tolerance {
                return None;
            }
            &st.u + &pg * (st.step / pg_norm)
        }
        StepRule::QuasiNewton {
            initial, max_step, ..
        } => {
            let dir = match &st.dir {
                Some(d) => d.clone(),
                None => {
                    let d = qn_direction(st, &pg, initial, max_step);
                    st.dir = Some(d.clone());
                    d
                }
            };
            let len = dir.amax() * st.step;
            if len <= cfg.step_tolerance {
                if st.reset || st.h.is_none() {
                    return None;
                }
                // The quasi-Newton direction failed: restart from the gradient once.
                st.h = None;
                st.reset = true;
                st.step = 1.0;
                let d = qn_direction(st, &pg, initial, max_step);
                st.dir = Some(d.clone());
                &st.u + d
            } else {
                &st.u + dir * st.step
            }
        }
        StepRule::Adam {
            lr,
            beta1,
            beta2,
            eps,
        } => {
            st.t += 1;
            st.m = &st.m * beta1 + &pg * (1.0 - beta1);
            st.v = &st.v * beta2 + pg.component_mul(&pg) * (1.0 - beta2);
            let mc = 1.0 - beta1.powi(st.t);
            let vc = 1.0 - beta2.powi(st.t);
            let step = DVector::from_fn(pg.len(), |i, _| {
                lr * (st.m[i] / mc) / ((st.v[i] / vc).sqrt() + eps)
            });
            &st.u + step
        }
        StepRule::AdaDelta { rho, eps, lr } => {
            st.m = &st.m * rho + pg.component_mul(&pg) * (1.0 - rho);
            let dx = DVector::from_fn(pg.len(), |i, _| {
                ((st.v[i] + eps).sqrt() / (st.m[i] + eps).sqrt()) * pg[i]
            });
            st.v = &st.v * rho + dx.component_mul(&dx) * (1.0 - rho);
            &st.u + dx * lr
        }
    };
    clip_unit(&mut u, width);
    let moved = (&u - &st.u).amax();
    if moved <= cfg.step_tolerance || moved == 0.0 {
        return None;
    }
    Some(u)
}

/// The quasi-Newton ascent direction on the free variables, scaled so that the first
/// trial (step 1) moves at most `max_step`.
fn qn_direction(st: &Start, pg: &DVector<f64>, initial: f64, max_step: f64) -> DVector<f64> {
    let mut d = match &st.h {
        Some(h) => {
            let mut d = h * pg;
            for i in 0..d.len() {
                if pg[i] == 0.0 {
                    d[i] = 0.0;
                }
            }
            if d.dot(pg) <= 0.0 {
                pg * (initial / pg.norm())
            } else {
                d
            }
        }
        None => pg * (initial / pg.norm()),
    };
    let amax = d.amax();
    if amax > max_step {
        d *= max_step / amax;
    }
    d
}

fn update(st: &mut Start, cfg: &DdpConfig, u_new: DVector<f64>, j_new: f64, g_new: DVector<f64>) {
    let improvement = j_new - st.j;
    // A trial that changes J by no more than the tolerance (accepted or not) counts
    // towards stopping.
    let small = improvement.abs() <= cfg.value_tolerance * (1.0 + st.j.abs());
    st.stall = if small { st.stall + 1 } else { 0 };
    match cfg.step {
        StepRule::Backtracking {
            grow,
            shrink,
            max_step,
            ..
        } => {
            if j_new.is_finite() && j_new > st.j {
                st.u = u_new;
                st.j = j_new;
                st.g = g_new;
                st.step = (st.step * grow).min(max_step);
            } else {
                st.step *= shrink;
            }
        }
        StepRule::QuasiNewton { shrink, .. } => {
            let s = &u_new - &st.u;
            let armijo = j_new >= st.j + 1e-4 * st.g.dot(&s);
            if j_new.is_finite() && j_new > st.j && armijo {
                // Minimisation of f = −J: y = ∇f(new) − ∇f(old) = −(g_new − g_old).
                let y = &st.g - &g_new;
                let sy = s.dot(&y);
                if sy > 1e-12 * s.norm() * y.norm() && sy > 0.0 {
                    let n = s.len();
                    let h =
                        st.h.take()
                            .unwrap_or_else(|| DMatrix::identity(n, n) * (sy / y.dot(&y)));
                    let rho = 1.0 / sy;
                    let hy = &h * &y;
                    let yhy = y.dot(&hy);
                    // H⁺ = H − ρ(s yᵀH + H y sᵀ) + (ρ² yᵀHy + ρ) s sᵀ.
                    let h_new = &h - (&s * hy.transpose() + &hy * s.transpose()) * rho
                        + (&s * s.transpose()) * (rho * rho * yhy + rho);
                    st.h = Some(h_new);
                }
                st.u = u_new;
                st.j = j_new;
                st.g = g_new;
                st.step = 1.0;
                st.dir = None;
                st.reset = false;
            } else {
                st.step *= shrink;
            }
        }
        StepRule::Adam { .. } | StepRule::AdaDelta { .. } => {
            if j_new.is_finite() {
                st.u = u_new;
                st.j = j_new;
                st.g = g_new;
            } else {
                st.active = false;
            }
        }
    }
    if st.j > st.best_j {
        st.best_j = st.j;
        st.best_u = st.u.clone();
    }
    if st.stall >= cfg.patience.max(1) {
        st.active = false;
        st.converged = true;
    }
}
