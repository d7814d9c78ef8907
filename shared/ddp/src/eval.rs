//! Evaluation of plans: the Gaussian forward pass through the chain from an observed
//! state, the objective `J = Σ E[R_k] + κ Σ std R_k`, and the backward pass of
//! vector-Jacobian products that gives `∂J/∂a` (ARCHITECTURE.md, “Stochastic DDP over the chain”).
//!
//! A batch of plans is a `P × S` matrix: the `P` action parameters of stages
//! `stage..N` stacked in stage order, one plan per column. The whole batch goes through
//! each stage's model as one call.
//!
//! The backward pass carries the adjoints of each state's mean and covariance,
//! `(∂J/∂μ_k, ∂J/∂Σ_k)`: each reward adds its `∂/∂μ` and `∂/∂Σ`, and each model maps
//! the adjoints of its output moments to those of its input moments
//! ([`StochasticModel::vjp_moments`](tasklevel_models::StochasticModel::vjp_moments)), through the covariance the next stage was given
//! (its diagonal, all of it, or none). When every model has exact moment gradients
//! ([`Evaluator::exact_gradient`]) this is the gradient of the full `J`. A model without
//! them gets the design's mean-only recursion `dJ/dx_k = ∇E[R_k] + (∂E[x_{k+1}]/∂x_k)ᵀ
//! dJ/dx_{k+1}`, which treats the state covariances as constants: the exact gradient of
//! [`Evaluator::evaluate_frozen`] at the reference point, and an approximation of the
//! full `J`'s whose quality depends on how fast the predicted covariances change with
//! the actions.

use crate::chain::{Actions, Chain};
use crate::error::DdpError;
use crate::expectation::{ExpectationMethod, RewardMoments, moments};
use nalgebra::{DMatrix, DVector};
use tasklevel_models::{BatchCov, GaussianBatch, ModelTape, OutputAdjoint, PredictionBatch};

/// What covariance is passed from one stage's output to the next stage's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CovPropagation {
    /// The diagonal of the predicted covariance (the design default).
    #[default]
    Diagonal,
    /// The full predicted covariance (for models that accept full input covariances).
    Full,
    /// None: every predicted covariance is dropped, so each model sees the previous
    /// model's mean and the rewards are taken at the predicted means (planning on the
    /// mean models only, the reference for what the uncertainty changes).
    MeanOnly,
    /// Each model sees the previous model's mean, and a reward's expectation uses the
    /// covariance its own stage's model predicts there: the model's error at the mean
    /// chain, without what the earlier stages' errors would add through it.
    OwnError,
}

/// Settings of the objective, shared by all planners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalConfig {
    /// Weight κ of the summed reward standard deviations: > 0 optimistic, < 0
    /// cautious. Default 0.
    pub kappa: f64,
    /// How the expected reward of a Gaussian state is computed. Default
    /// [`ExpectationMethod::Auto`].
    pub expectation: ExpectationMethod,
    /// Covariance passed between stages. Default [`CovPropagation::Diagonal`].
    pub covariance: CovPropagation,
    /// Threads a batch is split over (contiguous column blocks, each through the
    /// models on its own scoped thread). Results do not depend on it. Default 1.
    pub threads: usize,
    /// The backward pass follows the predicted covariances too, through the models that
    /// have exact moment gradients, so it gives the full `J`'s gradient. False: the
    /// mean-only recursion with covariances held for every model (the design's
    /// original, then finished by the planner's finite differences), for comparison.
    /// Default true.
    pub moment_gradients: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            kappa: 0.0,
            expectation: ExpectationMethod::Auto,
            covariance: CovPropagation::Diagonal,
            threads: 1,
            moment_gradients: true,
        }
    }
}

/// The distributions of one state over a batch of plans.
#[derive(Debug, Clone, PartialEq)]
pub struct StateBatch {
    /// `d × S` means.
    pub mean: DMatrix<f64>,
    /// `S` covariances of `d × d` (the full covariance predicted by the model; the
    /// observed state's own covariance at the first state).
    pub cov: Vec<DMatrix<f64>>,
    /// `E[R]` per plan (0 without reward or at the observed state).
    pub reward_mean: Vec<f64>,
    /// `std R` per plan (0 without reward or at the observed state).
    pub reward_std: Vec<f64>,
}

/// The evaluation of a batch of plans.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchEvaluation {
    /// `J` per plan; `-∞` for a plan whose prediction was not finite.
    pub value: Vec<f64>,
    /// `Σ_k E[R_k]` per plan.
    pub expected_return: Vec<f64>,
    /// `Σ_k std R_k` per plan (what κ weights).
    pub spread: Vec<f64>,
    /// States `x_stage … x_N` (`states[k − stage]`).
    pub states: Vec<StateBatch>,
}

/// Where a stage's action sits in the flat parameter vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ParamBlock {
    pub stage: usize,
    pub offset: usize,
    pub dim: usize,
}

/// Evaluates plans from an observed state at a given stage.
#[derive(Debug, Clone)]
pub struct Evaluator<'a> {
    chain: &'a Chain,
    stage: usize,
    x: DVector<f64>,
    x_cov: DMatrix<f64>,
    config: EvalConfig,
    blocks: Vec<ParamBlock>,
    n_params: usize,
}

impl<'a> Evaluator<'a> {
    /// An evaluator of plans for stages `stage..N` from the observed `x_stage`. Every model
    /// from `stage` on must be present and predictable.
    pub fn new(
        chain: &'a Chain,
        stage: usize,
        x: &[f64],
        config: EvalConfig,
    ) -> Result<Self, DdpError> {
        chain.ready_from(stage)?;
        let d = chain.state_dim(stage);
        if x.len() != d {
            return Err(DdpError::Dimension {
                what: "observed state",
                expected: d,
                got: x.len(),
            });
        }
        DdpError::check_finite("observed state", x)?;
        if !config.kappa.is_finite() {
            return Err(DdpError::Invalid {
                what: "kappa",
                why: "non-finite".into(),
            });
        }
        let mut blocks = Vec::new();
        let mut offset = 0;
        for n in stage..chain.n_stages() {
            let dim = chain.action_dim(n);
            if dim > 0 {
                blocks.push(ParamBlock {
                    stage: n,
                    offset,
                    dim,
                });
                offset += dim;
            }
        }
        Ok(Self {
            chain,
            stage,
            x: DVector::from_column_slice(x),
            x_cov: DMatrix::zeros(d, d),
            config,
            blocks,
            n_params: offset,
        })
    }

    /// Treats the observed state as uncertain with covariance `cov` (default: exact).
    pub fn with_state_cov(mut self, cov: DMatrix<f64>) -> Result<Self, DdpError> {
        let d = self.x.len();
        if cov.nrows() != d || cov.ncols() != d {
            return Err(DdpError::Dimension {
                what: "observed state covariance",
                expected: d,
                got: cov.nrows(),
            });
        }
        DdpError::check_finite("observed state covariance", cov.iter())?;
        self.x_cov = (&cov + cov.transpose()) * 0.5;
        Ok(self)
    }

    /// The chain.
    pub fn chain(&self) -> &Chain {
        self.chain
    }

    /// The stage planned from.
    pub fn stage(&self) -> usize {
        self.stage
    }

    /// The objective settings.
    pub fn config(&self) -> &EvalConfig {
        &self.config
    }

    /// Whether [`evaluate_with_gradient`](Self::evaluate_with_gradient) gives the
    /// gradient of the full `J`: every model planned through has exact moment gradients
    /// ([`StochasticModel::exact_moment_gradients`](tasklevel_models::StochasticModel::exact_moment_gradients)).
    pub fn exact_gradient(&self) -> bool {
        self.config.moment_gradients
            && (self.stage..self.chain.n_stages()).all(|n| {
                self.chain
                    .model(n)
                    .is_some_and(|m| m.exact_moment_gradients())
            })
    }

    /// Number of action parameters `P` of a plan.
    pub fn n_params(&self) -> usize {
        self.n_params
    }

    pub(crate) fn blocks(&self) -> &[ParamBlock] {
        &self.blocks
    }

    /// Lower and upper limits of the flat parameter vector.
    pub fn param_bounds(&self) -> (DVector<f64>, DVector<f64>) {
        let mut lo = DVector::zeros(self.n_params);
        let mut hi = DVector::zeros(self.n_params);
        for b in &self.blocks {
            if let Some(bounds) = self.chain.action_bounds(b.stage) {
                lo.rows_mut(b.offset, b.dim).copy_from(bounds.lower());
                hi.rows_mut(b.offset, b.dim).copy_from(bounds.upper());
            }
        }
        (lo, hi)
    }

    /// The flat parameter vector of `actions` (indexed by absolute stage; entries before
    /// the stage planned from are ignored). Each planned action must be present with the
    /// right dimension.
    pub fn pack(&self, actions: &[Option<DVector<f64>>]) -> Result<DVector<f64>, DdpError> {
        let mut p = DVector::zeros(self.n_params);
        for b in &self.blocks {
            let a = actions
                .get(b.stage)
                .and_then(Option::as_ref)
                .ok_or_else(|| DdpError::Invalid {
                    what: "actions",
                    why: format!("no action for stage {}", b.stage),
                })?;
            if a.len() != b.dim {
                return Err(DdpError::Dimension {
                    what: "action",
                    expected: b.dim,
                    got: a.len(),
                });
            }
            p.rows_mut(b.offset, b.dim).copy_from(a);
        }
        Ok(p)
    }

    /// Actions (indexed by absolute stage) from a flat parameter vector.
    pub fn unpack(&self, params: &[f64]) -> Actions {
        let mut actions: Actions = vec![None; self.chain.n_stages()];
        for b in &self.blocks {
            if let Some(slot) = actions.get_mut(b.stage) {
                *slot = params
                    .get(b.offset..b.offset + b.dim)
                    .map(DVector::from_column_slice);
            }
        }
        actions
    }

    /// Evaluates a `P × S` batch of plans.
    pub fn evaluate(&self, params: &DMatrix<f64>) -> Result<BatchEvaluation, DdpError> {
        Ok(self.split(params, false)?.0)
    }

    /// `J` of every column of `params`, evaluated in forward batches of at most
    /// `batch_size` columns (memory stays bounded for large screens and grids).
    pub fn values(&self, params: &DMatrix<f64>, batch_size: usize) -> Result<Vec<f64>, DdpError> {
        let mut values = Vec::with_capacity(params.ncols());
        let mut first = 0;
        while first < params.ncols() {
            let n = batch_size.max(1).min(params.ncols() - first);
            values.extend(self.evaluate(&params.columns(first, n).into_owned())?.value);
            first += n;
        }
        Ok(values)
    }

    /// Evaluates a batch and returns `∂J/∂params` (`P × S`) from the backward pass (the
    /// full `J`'s gradient when [`exact_gradient`](Self::exact_gradient) holds).
    pub fn evaluate_with_gradient(
        &self,
        params: &DMatrix<f64>,
    ) -> Result<(BatchEvaluation, DMatrix<f64>), DdpError> {
        self.split(params, true)
    }

    fn single(
        &self,
        params: &DMatrix<f64>,
        gradient: bool,
    ) -> Result<(BatchEvaluation, DMatrix<f64>), DdpError> {
        if gradient {
            let (eval, tapes, grads) = self.forward(params, true, None)?;
            let g = self.backward(params.ncols(), &eval, &tapes, &grads)?;
            Ok((eval, g))
        } else {
            Ok((
                self.forward(params, false, None)?.0,
                DMatrix::zeros(params.nrows(), 0),
            ))
        }
    }

    /// Runs [`single`](Self::single) on contiguous column blocks on scoped threads and
    /// joins the results in column order.
    fn split(
        &self,
        params: &DMatrix<f64>,
        gradient: bool,
    ) -> Result<(BatchEvaluation, DMatrix<f64>), DdpError> {
        const MIN_COLUMNS: usize = 4;
        let s = params.ncols();
        let threads = self.config.threads.min(s / MIN_COLUMNS).max(1);
        if threads == 1 {
            return self.single(params, gradient);
        }
        self.check_params(params)?;
        let chunk = s.div_ceil(threads);
        let blocks: Vec<(usize, usize)> = (0..s)
            .step_by(chunk)
            .map(|first| (first, chunk.min(s - first)))
            .collect();
        let results: Vec<Result<(BatchEvaluation, DMatrix<f64>), DdpError>> =
            std::thread::scope(|scope| {
                let handles: Vec<_> = blocks
                    .iter()
                    .map(|&(first, n)| {
                        let block = params.columns(first, n).into_owned();
                        scope.spawn(move || self.single(&block, gradient))
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join().unwrap_or_else(|_| {
                            Err(DdpError::Numerical("an evaluation thread panicked".into()))
                        })
                    })
                    .collect()
            });
        let mut parts = Vec::with_capacity(results.len());
        for r in results {
            parts.push(r?);
        }
        Ok(join(parts, params.nrows()))
    }

    /// Evaluates a batch with every state covariance (model inputs and rewards) held at
    /// the values in `reference` (an evaluation of a batch with the same number of
    /// columns). For models without exact moment gradients the gradient of
    /// [`evaluate_with_gradient`](Self::evaluate_with_gradient) is the exact gradient of
    /// this function at the reference plans.
    pub fn evaluate_frozen(
        &self,
        params: &DMatrix<f64>,
        reference: &BatchEvaluation,
    ) -> Result<BatchEvaluation, DdpError> {
        if reference.states.len() != self.chain.n_stages() - self.stage + 1
            || reference.value.len() != params.ncols()
        {
            return Err(DdpError::Invalid {
                what: "reference evaluation",
                why: "it belongs to another stage or batch size".into(),
            });
        }
        Ok(self.forward(params, false, Some(reference))?.0)
    }

    fn check_params(&self, params: &DMatrix<f64>) -> Result<(), DdpError> {
        if params.nrows() != self.n_params {
            return Err(DdpError::Dimension {
                what: "plan parameters",
                expected: self.n_params,
                got: params.nrows(),
            });
        }
        if params.ncols() == 0 {
            return Err(DdpError::Invalid {
                what: "plan batch",
                why: "empty".into(),
            });
        }
        DdpError::check_finite("plan parameters", params.iter())
    }

    #[allow(clippy::type_complexity)]
    fn forward(
        &self,
        params: &DMatrix<f64>,
        with_tape: bool,
        frozen: Option<&BatchEvaluation>,
    ) -> Result<
        (
            BatchEvaluation,
            Vec<ModelTape>,
            Vec<Vec<Option<ObjectiveGrad>>>,
        ),
        DdpError,
    > {
        self.check_params(params)?;
        let s = params.ncols();
        let n_stages = self.chain.n_stages();
        let kappa = self.config.kappa;
        let mut valid = vec![true; s];
        let mut value = vec![0.0; s];
        let mut expected = vec![0.0; s];
        let mut spread = vec![0.0; s];
        let mut tapes = Vec::with_capacity(n_stages - self.stage);
        // grads[k - stage - 1][col]: ∂(E[R_k] + κ std R_k)/∂(μ_k, Σ_k), None without
        // reward or tape.
        let mut reward_grads = Vec::with_capacity(n_stages - self.stage);

        let d0 = self.x.len();
        let mut mean = DMatrix::from_fn(d0, s, |i, _| self.x[i]);
        let mean_only = self.config.covariance == CovPropagation::MeanOnly;
        let means_in = mean_only || self.config.covariance == CovPropagation::OwnError;
        let x_cov = if means_in {
            DMatrix::zeros(d0, d0)
        } else {
            self.x_cov.clone()
        };
        let mut cov = vec![x_cov; s];
        let mut states = vec![StateBatch {
            mean: mean.clone(),
            cov: cov.clone(),
            reward_mean: vec![0.0; s],
            reward_std: vec![0.0; s],
        }];

        for n in self.stage..n_stages {
            let model = self.chain.model(n).ok_or(DdpError::MissingModel(n))?;
            let dx = self.chain.state_dim(n);
            let da = self.chain.action_dim(n);
            let din = dx + da;
            let offset = self.blocks.iter().find(|b| b.stage == n).map(|b| b.offset);
            let mut input = DMatrix::zeros(din, s);
            input.rows_mut(0, dx).copy_from(&mean);
            if let Some(off) = offset {
                input.rows_mut(dx, da).copy_from(&params.rows(off, da));
            }
            let in_cov: &[DMatrix<f64>] = match frozen {
                Some(f) => &f.states[n - self.stage].cov,
                None => &cov,
            };
            // The action's execution spread (constant, so the frozen gradient stays exact).
            let noise = self.chain.action_noise(n).filter(|_| offset.is_some());
            let batch_cov = if noise.is_none() && in_cov.iter().all(|c| c.iter().all(|v| *v == 0.0))
            {
                BatchCov::Zero
            } else {
                match self.config.covariance {
                    CovPropagation::MeanOnly | CovPropagation::OwnError => BatchCov::Zero,
                    CovPropagation::Diagonal => {
                        let mut v = DMatrix::zeros(din, s);
                        for (j, c) in in_cov.iter().enumerate() {
                            for i in 0..dx {
                                v[(i, j)] = c[(i, i)].max(0.0);
                            }
                            if let Some(sd) = noise {
                                for (i, sd) in sd.iter().enumerate() {
                                    v[(dx + i, j)] = sd * sd;
                                }
                            }
                        }
                        BatchCov::Diagonal(v)
                    }
                    CovPropagation::Full => BatchCov::Full(
                        in_cov
                            .iter()
                            .map(|c| {
                                let mut m = DMatrix::zeros(din, din);
                                m.view_mut((0, 0), (dx, dx)).copy_from(c);
                                if let Some(sd) = noise {
                                    for (i, sd) in sd.iter().enumerate() {
                                        m[(dx + i, dx + i)] = sd * sd;
                                    }
                                }
                                m
                            })
                            .collect(),
                    ),
                }
            };
            let batch = GaussianBatch {
                mean: input,
                cov: batch_cov,
            };
            let pred: PredictionBatch = if with_tape {
                let (p, t) = model
                    .predict_with_tape(&batch)
                    .map_err(|source| DdpError::Model { stage: n, source })?;
                tapes.push(t);
                p
            } else {
                model
                    .predict(&batch)
                    .map_err(|source| DdpError::Model { stage: n, source })?
            };
            let dy = self.chain.state_dim(n + 1);
            if pred.mean.nrows() != dy || pred.mean.ncols() != s || pred.cov.len() != s {
                return Err(DdpError::Model {
                    stage: n,
                    source: tasklevel_models::ModelError::Dimension {
                        what: "prediction",
                        expected: dy,
                        got: pred.mean.nrows(),
                    },
                });
            }
            if pred.cov.iter().any(|c| c.nrows() != dy || c.ncols() != dy) {
                return Err(DdpError::Model {
                    stage: n,
                    source: tasklevel_models::ModelError::Dimension {
                        what: "predicted covariance",
                        expected: dy,
                        got: 0,
                    },
                });
            }
            mean = pred.mean;
            cov = pred.cov;
            if mean_only {
                for c in cov.iter_mut() {
                    c.fill(0.0);
                }
            }
            // Columns with non-finite predictions are invalid; sanitise them so that the
            // rest of the batch can still flow through the next models.
            for j in 0..s {
                let finite = mean.column(j).iter().all(|v| v.is_finite())
                    && cov[j].iter().all(|v| v.is_finite());
                if !finite {
                    valid[j] = false;
                }
                if !valid[j] {
                    mean.column_mut(j).fill(0.0);
                    cov[j].fill(0.0);
                }
            }
            let k = n + 1;
            let mut r_mean = vec![0.0; s];
            let mut r_std = vec![0.0; s];
            let mut grads = Vec::new();
            if let Some(reward) = self.chain.reward(k) {
                let r_cov: &[DMatrix<f64>] = match frozen {
                    Some(f) => &f.states[k - self.stage].cov,
                    None => &cov,
                };
                grads.reserve(s);
                for j in 0..s {
                    if !valid[j] {
                        grads.push(None);
                        continue;
                    }
                    let col: Vec<f64> = mean.column(j).iter().copied().collect();
                    let method = self.config.expectation;
                    match moments(reward.as_ref(), &col, &r_cov[j], method, with_tape) {
                        Ok(m) => {
                            r_mean[j] = m.mean;
                            r_std[j] = m.std();
                            grads.push(with_tape.then(|| objective_grad(&m, kappa)));
                        }
                        Err(DdpError::Numerical(_)) => {
                            valid[j] = false;
                            grads.push(None);
                        }
                        Err(e) => return Err(e),
                    }
                }
            }
            for j in 0..s {
                expected[j] += r_mean[j];
                spread[j] += r_std[j];
            }
            reward_grads.push(grads);
            states.push(StateBatch {
                mean: mean.clone(),
                cov: cov.clone(),
                reward_mean: r_mean,
                reward_std: r_std,
            });
        }
        for j in 0..s {
            value[j] = if valid[j] {
                expected[j] + kappa * spread[j]
            } else {
                f64::NEG_INFINITY
            };
            if !value[j].is_finite() {
                value[j] = f64::NEG_INFINITY;
            }
        }
        Ok((
            BatchEvaluation {
                value,
                expected_return: expected,
                spread,
                states,
            },
            tapes,
            reward_grads,
        ))
    }

    fn backward(
        &self,
        s: usize,
        eval: &BatchEvaluation,
        tapes: &[ModelTape],
        reward_grads: &[Vec<Option<ObjectiveGrad>>],
    ) -> Result<DMatrix<f64>, DdpError> {
        let mut out = DMatrix::zeros(self.n_params, s);
        let Some(first) = self.blocks.first().map(|b| b.stage) else {
            return Ok(out);
        };
        let n_stages = self.chain.n_stages();
        let covariance = self.config.covariance;
        let dn = self.chain.state_dim(n_stages);
        // Adjoints of state k's mean (one column per plan) and of its covariance as the
        // model predicted it (one matrix per plan).
        let mut g = DMatrix::zeros(dn, s);
        // Covariance adjoints are carried only where some model can take them; empty else.
        let track_cov = self.config.moment_gradients && covariance != CovPropagation::MeanOnly;
        let mut gc = if track_cov {
            vec![DMatrix::zeros(dn, dn); s]
        } else {
            Vec::new()
        };
        for k in (first + 1..=n_stages).rev() {
            let idx = k - self.stage - 1;
            for (j, rg) in reward_grads[idx].iter().enumerate() {
                if let Some(rg) = rg {
                    let mut c = g.column_mut(j);
                    c += &rg.mean;
                    if let Some(c) = gc.get_mut(j) {
                        *c += &rg.cov;
                    }
                }
            }
            for (j, v) in eval.value.iter().enumerate() {
                if !v.is_finite() {
                    g.column_mut(j).fill(0.0);
                    if let Some(c) = gc.get_mut(j) {
                        c.fill(0.0);
                    }
                }
            }
            let n = k - 1;
            let model = self.chain.model(n).ok_or(DdpError::MissingModel(n))?;
            let dx = self.chain.state_dim(n);
            let da = self.chain.action_dim(n);
            let tape = &tapes[n - self.stage];
            let moments = track_cov && model.exact_moment_gradients();
            let (v, input_cov) = if moments {
                let adj = model
                    .vjp_moments(tape, OutputAdjoint::of_moments(&g, &gc))
                    .map_err(|source| DdpError::Model { stage: n, source })?;
                if adj.cov.len() != s || adj.cov.iter().any(|c| c.shape() != (dx + da, dx + da)) {
                    return Err(adjoint_shape_error(n, dx + da));
                }
                (adj.mean, Some(adj.cov))
            } else {
                let v = model
                    .vjp_mean(tape, &g)
                    .map_err(|source| DdpError::Model { stage: n, source })?;
                (v, None)
            };
            if v.nrows() != dx + da || v.ncols() != s {
                return Err(adjoint_shape_error(n, dx + da));
            }
            if let Some(b) = self.blocks.iter().find(|b| b.stage == n) {
                out.rows_mut(b.offset, da).copy_from(&v.rows(dx, da));
            }
            g = v.rows(0, dx).into_owned();
            // The adjoint of state n's predicted covariance, through what the forward pass
            // made of it for this model's input (the action's spread is a constant).
            if !track_cov {
                continue;
            }
            let predicted = &eval.states[n - self.stage].cov;
            gc = (0..s)
                .map(|j| {
                    let mut c = DMatrix::zeros(dx, dx);
                    if let Some(adj) = &input_cov {
                        match covariance {
                            CovPropagation::Diagonal => {
                                for i in 0..dx {
                                    if predicted[j][(i, i)] >= 0.0 {
                                        c[(i, i)] = adj[j][(i, i)];
                                    }
                                }
                            }
                            CovPropagation::Full => {
                                c.copy_from(&adj[j].view((0, 0), (dx, dx)));
                            }
                            CovPropagation::MeanOnly | CovPropagation::OwnError => {}
                        }
                    }
                    c
                })
                .collect();
        }
        for (j, v) in eval.value.iter().enumerate() {
            let col = out.column(j);
            if !v.is_finite() || !col.iter().all(|x| x.is_finite()) {
                out.column_mut(j).fill(0.0);
            }
        }
        Ok(out)
    }
}

fn adjoint_shape_error(stage: usize, expected: usize) -> DdpError {
    DdpError::Model {
        stage,
        source: tasklevel_models::ModelError::Dimension {
            what: "vector-Jacobian product",
            expected,
            got: 0,
        },
    }
}

/// Concatenates evaluations (and gradients) of consecutive column blocks.
fn join(parts: Vec<(BatchEvaluation, DMatrix<f64>)>, p: usize) -> (BatchEvaluation, DMatrix<f64>) {
    let total: usize = parts.iter().map(|(e, _)| e.value.len()).sum();
    let n_states = parts.first().map_or(0, |(e, _)| e.states.len());
    let mut value = Vec::with_capacity(total);
    let mut expected_return = Vec::with_capacity(total);
    let mut spread = Vec::with_capacity(total);
    let mut states: Vec<StateBatch> = (0..n_states)
        .map(|k| {
            let d = parts[0].0.states[k].mean.nrows();
            StateBatch {
                mean: DMatrix::zeros(d, total),
                cov: Vec::with_capacity(total),
                reward_mean: Vec::with_capacity(total),
                reward_std: Vec::with_capacity(total),
            }
        })
        .collect();
    let with_grad = parts.iter().all(|(_, g)| g.ncols() > 0);
    let mut grad = DMatrix::zeros(p, if with_grad { total } else { 0 });
    let mut first = 0;
    for (e, g) in parts {
        let n = e.value.len();
        value.extend(e.value);
        expected_return.extend(e.expected_return);
        spread.extend(e.spread);
        for (dst, src) in states.iter_mut().zip(e.states) {
            dst.mean.columns_mut(first, n).copy_from(&src.mean);
            dst.cov.extend(src.cov);
            dst.reward_mean.extend(src.reward_mean);
            dst.reward_std.extend(src.reward_std);
        }
        if with_grad {
            grad.columns_mut(first, n).copy_from(&g);
        }
        first += n;
    }
    (
        BatchEvaluation {
            value,
            expected_return,
            spread,
            states,
        },
        grad,
    )
}

/// `∂(E[R] + κ std R)` with respect to a state's mean and covariance.
struct ObjectiveGrad {
    mean: DVector<f64>,
    cov: DMatrix<f64>,
}

fn objective_grad(m: &RewardMoments, kappa: f64) -> ObjectiveGrad {
    if kappa == 0.0 {
        ObjectiveGrad {
            mean: m.grad_mean.clone(),
            cov: m.cov_grad_mean.clone(),
        }
    } else {
        ObjectiveGrad {
            mean: &m.grad_mean + m.grad_std() * kappa,
            cov: &m.cov_grad_mean + m.cov_grad_std() * kappa,
        }
    }
}
