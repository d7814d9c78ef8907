//! The stochastic neural network of ARCHITECTURE.md (“Stochastic network”): a mean net F and an error net ΔF of the
//! same shape, online training on all samples (warm started), optional standardisation
//! kept inside the model so that the API speaks raw units, moment propagation, VJP and
//! serialisation.

use crate::error_model::{self, ErrorCalibration, ErrorTargets};
use crate::io::{self, ModelKind};
use crate::linear;
use crate::mlp::{GradientMode, Loss, Mlp};
use crate::propagation::{self, ErrorTerm, InputAdjoint, NetTape, OutputAdjoint, PropagationMode};
use crate::special::SpecialFns;
use crate::train::{NetTrainStats, OptimizerState, TrainConfig};
use crate::{
    BatchCov, GaussianBatch, ModelError, ModelTape, OnlineModel, PredictionBatch, StochasticModel,
    TrainReport,
};
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU64, Ordering};

static NEXT_UID: AtomicU64 = AtomicU64::new(1);

/// Mixes fold indices and retrain counts into seeds of the fold nets.
const FOLD_SEED: u64 = 0xD1B5_4A32_D192_ED03;

fn new_uid() -> u64 {
    NEXT_UID.fetch_add(1, Ordering::Relaxed)
}

/// Configuration of a stochastic NN. Construct with a preset and adjust fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NnConfig {
    /// Hidden layer sizes (paper: 200, 200, 200).
    pub hidden: Vec<usize>,
    /// Schedule of the mean net.
    pub train_mean: TrainConfig,
    /// Schedule of the error net.
    pub train_err: TrainConfig,
    /// β of the error net's asymmetric loss (paper 0.1).
    pub error_neg_weight: f64,
    /// What the error net is trained on: in-sample residuals (the paper, every preset's
    /// default) or out-of-sample ones (see [`ErrorTargets`]).
    pub error_targets: ErrorTargets,
    /// Bias initialisation range of the mean net (paper U[−1, 1]).
    pub bias_init_mean: (f64, f64),
    /// Bias initialisation range of the error net (paper U[0, 0.5]).
    pub bias_init_err: (f64, f64),
    /// Standardise inputs and outputs from the data (inside the model).
    pub standardize: bool,
    /// Smallest standard deviation used for standardising (raw units): a coordinate
    /// that barely varies in the data is not blown up. An input that never varied is
    /// ignored instead (the data say nothing of its effect, and a new value of it at
    /// query time must not become a huge normalised input).
    pub std_floor: f64,
    /// Gradient of `E[y]` in the diagonal mode: exact or the original's mean path only (the
    /// other modes' gradients are exact).
    pub gradient: GradientMode,
    /// Fast (vectorised, erfc ~1e-7) or precise (libm) special functions.
    pub special: SpecialFns,
    /// The model is predictable once trained on at least this many samples.
    pub min_samples: usize,
    /// Seed of every random choice (initialisation, shuffling, dropout).
    pub seed: u64,
    /// How a Gaussian input is pushed through the nets (every preset: the paper's
    /// diagonal propagation, until a study picks the default).
    #[serde(default)]
    pub propagation: PropagationMode,
    /// Which error-net term enters the predicted covariance: ΔF(μ)² (the paper, every
    /// preset) or E[ΔF(x)²] under the input distribution.
    #[serde(default)]
    pub error_term: ErrorTerm,
    /// A linear part under the mean net, refit by ridge regression (this penalty, in
    /// standardised units) at every retrain; the mean net learns what it leaves. None:
    /// no linear part (the paper, every preset).
    #[serde(default)]
    pub linear_ridge: Option<f64>,
    /// Weight of the fold nets' disagreement in the predicted covariance (cross-validated
    /// error targets only): `w · (K−1)/K · Σⱼ (fⱼ(μ) − f̄(μ))²` over the K trained fold
    /// nets, the delete-a-group jackknife estimate of the variance of the fit itself.
    /// The error net learns how far the fit was off where there were samples; the spread
    /// of fits on different subsets grows where there were none. 0: off (the paper,
    /// every preset).
    #[serde(default)]
    pub disagreement: f64,
    /// How the error net's output becomes a standard deviation: as it is (the paper,
    /// every preset) or divided by what the error loss learns of Gaussian residuals
    /// (see [`ErrorCalibration`]).
    #[serde(default)]
    pub error_calibration: ErrorCalibration,
}

impl NnConfig {
    /// The paper: 3×200 ReLU, AdaDelta (ρ 0.9, ε 1e-6), batch 10, ≤ 5000 updates, the
    /// loss-spread stopping rule (every 50, α 0.4, 1e-3), dropout 0.01, biases
    /// U[−1,1] / U[0,0.5], β 0.1, no standardisation (as the original).
    pub fn paper(seed: u64) -> Self {
        Self {
            hidden: vec![200, 200, 200],
            train_mean: TrainConfig::paper(),
            train_err: TrainConfig::paper(),
            error_neg_weight: 0.1,
            error_targets: ErrorTargets::InSample,
            bias_init_mean: (-1.0, 1.0),
            bias_init_err: (0.0, 0.5),
            standardize: false,
            std_floor: 1e-3,
            gradient: GradientMode::Exact,
            special: SpecialFns::Fast,
            min_samples: 3,
            seed,
            propagation: PropagationMode::Diagonal,
            error_term: ErrorTerm::AtMean,
            linear_ridge: None,
            disagreement: 0.0,
            error_calibration: ErrorCalibration::None,
        }
    }

    /// The paper's architecture and losses with Adam (lr 1e-3), standardisation, and a
    /// finer stopping threshold (1e-4: the error net's loss is small, and 1e-3 stops it
    /// after a few hundred updates).
    pub fn adam(seed: u64) -> Self {
        let mut t = TrainConfig::adam();
        t.stop_stddev = 1e-4;
        Self {
            train_mean: t.clone(),
            train_err: t,
            standardize: true,
            ..Self::paper(seed)
        }
    }

    /// Small and fast for online runs in tests: 2×32, Adam lr 3e-3, ≤ 600 updates,
    /// no dropout, standardised.
    pub fn fast(seed: u64) -> Self {
        Self {
            hidden: vec![32, 32],
            train_mean: TrainConfig::fast(),
            train_err: TrainConfig::fast(),
            standardize: true,
            ..Self::paper(seed)
        }
    }

    /// The paper's architecture (3×200) and losses for the online learner: as
    /// [`adam`](Self::adam) (Adam lr 1e-3, standardised, stopping rule at 1e-4) but at
    /// most 400 updates per net and retrain. Retrained after every sample (warm start),
    /// each retrain continues from a model that already fits all but one sample; the
    /// `adam` preset's mean net runs into its 5000-update cap from ~30 samples on
    /// (1.3–1.7 s cpu per retrain), this one stops at 600–650 updates for both nets
    /// (mean 0.17 s, worst 0.33 s cpu; 2-core machine under load: README, "retrain").
    /// On a synthetic 5→5 map, 60 online samples, held-out RMSE 0.31 vs 0.41 with a
    /// 1000-update cap: more updates per retrain over-fit the few samples.
    pub fn online(seed: u64) -> Self {
        let mut c = Self::adam(seed);
        c.train_mean.max_updates = 400;
        c.train_err.max_updates = 400;
        c
    }

    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |why: String| ModelError::Invalid {
            what: "NN config",
            why,
        };
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(bad(format!(
                "hidden layers must be non-empty and > 0: {:?}",
                self.hidden
            )));
        }
        self.train_mean
            .validate()
            .map_err(|e| bad(format!("train_mean: {e}")))?;
        self.train_err
            .validate()
            .map_err(|e| bad(format!("train_err: {e}")))?;
        if !(self.std_floor > 0.0 && self.std_floor.is_finite()) {
            return Err(bad(format!("std_floor {} must be > 0", self.std_floor)));
        }
        if !(self.error_neg_weight >= 0.0 && self.error_neg_weight.is_finite()) {
            return Err(bad(format!("error_neg_weight {}", self.error_neg_weight)));
        }
        if let Some(r) = self.linear_ridge
            && !(r >= 0.0 && r.is_finite())
        {
            return Err(bad(format!("linear_ridge {r} must be finite and >= 0")));
        }
        if !(self.disagreement >= 0.0 && self.disagreement.is_finite()) {
            return Err(bad(format!(
                "disagreement {} must be finite and >= 0",
                self.disagreement
            )));
        }
        if self.disagreement > 0.0 && self.error_targets != ErrorTargets::CrossValidated {
            return Err(bad(format!(
                "disagreement {} needs the fold nets of error targets {}, not {}",
                self.disagreement,
                ErrorTargets::CrossValidated,
                self.error_targets
            )));
        }
        Ok(())
    }
}

/// Affine standardisation x_n = (x − mean)/std per coordinate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Affine {
    mean: Vec<f64>,
    std: Vec<f64>,
}

impl Affine {
    fn identity(d: usize) -> Self {
        Self {
            mean: vec![0.0; d],
            std: vec![1.0; d],
        }
    }

    /// From the rows of a `d × N` column-major data block; a coordinate whose spread is
    /// below `floor` gets `floor`, or with `ignore_constant`, when it never varied, an
    /// infinite scale (its normalised value is 0 whatever its value: the data say
    /// nothing of its effect).
    fn from_data(data: &[f64], d: usize, floor: f64, ignore_constant: bool) -> Self {
        let n = data.len() / d.max(1);
        let mut mean = vec![0.0; d];
        let mut std = vec![1.0; d];
        if n == 0 {
            return Self { mean, std };
        }
        for j in 0..d {
            let m = (0..n).map(|i| data[i * d + j]).sum::<f64>() / n as f64;
            let var = (0..n).map(|i| (data[i * d + j] - m).powi(2)).sum::<f64>() / n as f64;
            let s = var.sqrt();
            mean[j] = m;
            // Constant to rounding (a carried context value): a spread that is really
            // there, however small, is not, and once a coordinate varied it never gets
            // back below this.
            let constant = s <= 1e-12 * m.abs().max(1.0);
            std[j] = if ignore_constant && constant {
                f64::INFINITY
            } else {
                s.max(floor)
            };
        }
        Self { mean, std }
    }
}

/// Tape of a NN forward pass.
#[derive(Debug)]
struct NnTape {
    uid: u64,
    version: u64,
    n: usize,
    mean: NetTape,
    err: ErrorPart,
}

/// The error net's part of a prediction (normalised units).
#[derive(Debug)]
struct ErrorPart {
    /// The normalised input means (the error net's input for [`ErrorTerm::AtMean`]).
    mu: DMatrix<f64>,
    /// ΔF(μ) or E[ΔF(x)], `out × n`.
    mean: DMatrix<f64>,
    /// What enters the covariance's diagonal, `out × n`.
    var: DMatrix<f64>,
    /// The error net's propagation tape ([`ErrorTerm::Expected`] with a tape only).
    tape: Option<NetTape>,
    /// Per trained fold net j, fⱼ(μ) − f̄(μ) (`out × n`), when the disagreement term is on.
    spread: Vec<(usize, DMatrix<f64>)>,
}

/// The stochastic neural network (mean net + error net).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StochasticNn {
    config: NnConfig,
    in_dim: usize,
    out_dim: usize,
    mean_net: Mlp,
    err_net: Mlp,
    opt_mean: OptimizerState,
    opt_err: OptimizerState,
    /// Raw samples, column-major (`in × N` and `out × N`).
    data_x: Vec<f64>,
    data_y: Vec<f64>,
    /// |F_before(x_i) − y_i| per sample (raw units, `out × N` like `data_y`): the
    /// residual of the mean net as it was when sample i arrived; NaN until the first
    /// training for samples that arrived before it (then filled, see
    /// [`ErrorTargets::Prequential`]).
    preq_resid: Vec<f64>,
    /// Fold nets of [`ErrorTargets::CrossValidated`] and their optimiser states (empty
    /// in the other modes).
    fold_nets: Vec<Mlp>,
    fold_opts: Vec<OptimizerState>,
    /// Per fold net: `None` until it was first trained, then its linear part `[A b]` as
    /// [`linear`](Self::linear) (empty without one).
    pub(crate) fold_fits: Vec<Option<Vec<f64>>>,
    norm_x: Affine,
    norm_y: Affine,
    /// Number of retrains done; 0 = never trained.
    num_train: u64,
    /// Samples the last retrain used.
    trained_on: usize,
    /// The linear part `[A b]` (`out × (in + 1)`, column-major, standardised units) when
    /// the config asks for one and it has been fit; empty otherwise.
    linear: Vec<f64>,
    #[serde(skip, default = "new_uid")]
    uid: u64,
}

impl StochasticNn {
    /// A fresh, untrained model.
    pub fn new(in_dim: usize, out_dim: usize, config: NnConfig) -> Result<Self, ModelError> {
        config.validate()?;
        if in_dim == 0 || out_dim == 0 {
            return Err(ModelError::Invalid {
                what: "dimensions",
                why: format!("{in_dim} → {out_dim}"),
            });
        }
        let mut sizes = vec![in_dim];
        sizes.extend(&config.hidden);
        sizes.push(out_dim);
        let mut rng = StdRng::seed_from_u64(config.seed);
        let mean_net = Mlp::new(&sizes, config.bias_init_mean, &mut rng)?;
        let err_net = Mlp::new(&sizes, config.bias_init_err, &mut rng)?;
        let opt_mean = OptimizerState::new(config.train_mean.optimizer, &mean_net.param_lens());
        let opt_err = OptimizerState::new(config.train_err.optimizer, &err_net.param_lens());
        let (mut fold_nets, mut fold_opts) = (Vec::new(), Vec::new());
        if config.error_targets == ErrorTargets::CrossValidated {
            for j in 0..error_model::FOLDS {
                let mut rng =
                    StdRng::seed_from_u64(config.seed ^ FOLD_SEED.wrapping_mul(j as u64 + 1));
                let net = Mlp::new(&sizes, config.bias_init_mean, &mut rng)?;
                fold_opts.push(OptimizerState::new(
                    config.train_mean.optimizer,
                    &net.param_lens(),
                ));
                fold_nets.push(net);
            }
        }
        Ok(Self {
            in_dim,
            out_dim,
            mean_net,
            err_net,
            opt_mean,
            opt_err,
            data_x: Vec::new(),
            data_y: Vec::new(),
            preq_resid: Vec::new(),
            fold_fits: vec![None; fold_nets.len()],
            fold_nets,
            fold_opts,
            norm_x: Affine::identity(in_dim),
            norm_y: Affine::identity(out_dim),
            num_train: 0,
            trained_on: 0,
            linear: Vec::new(),
            uid: new_uid(),
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &NnConfig {
        &self.config
    }

    /// Sets the number format of the prediction products of every net (training stays
    /// in f64; a decoded model predicts in f64 until this is called).
    pub fn set_prediction_precision(&mut self, precision: crate::Precision) {
        self.mean_net.set_prediction_precision(precision);
        self.err_net.set_prediction_precision(precision);
        for net in &mut self.fold_nets {
            net.set_prediction_precision(precision);
        }
    }

    /// Chooses the gradient mode used by later forward passes with tape.
    pub fn set_gradient_mode(&mut self, mode: GradientMode) {
        self.config.gradient = mode;
    }

    /// Chooses fast or precise special functions.
    pub fn set_special_fns(&mut self, fns: SpecialFns) {
        self.config.special = fns;
    }

    /// Chooses how later predictions propagate their input distribution.
    pub fn set_propagation(&mut self, mode: PropagationMode) {
        self.config.propagation = mode;
    }

    /// Chooses the error-net term of later predictions.
    pub fn set_error_term(&mut self, term: ErrorTerm) {
        self.config.error_term = term;
    }

    /// The mean net (normalised units when standardising).
    pub fn mean_net(&self) -> &Mlp {
        &self.mean_net
    }

    /// The error net (normalised units when standardising).
    pub fn err_net(&self) -> &Mlp {
        &self.err_net
    }

    /// Number of retrains done.
    pub fn num_train(&self) -> u64 {
        self.num_train
    }

    /// Adds many samples (columns of `x`: `in × N`, `y`: `out × N`) without training,
    /// recording the current mean net's residual on each (its prequential residual).
    pub fn add_samples(&mut self, x: &DMatrix<f64>, y: &DMatrix<f64>) -> Result<(), ModelError> {
        check_samples(self.in_dim, self.out_dim, x, y)?;
        let resid = if self.num_train > 0 {
            let r = (self.predict_mean_deterministic(x)? - y).abs();
            if r.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::Numerical(
                    "mean net residual of a new sample is not finite".into(),
                ));
            }
            r
        } else {
            DMatrix::from_element(y.nrows(), y.ncols(), f64::NAN)
        };
        self.data_x.extend_from_slice(x.as_slice());
        self.data_y.extend_from_slice(y.as_slice());
        self.preq_resid.extend_from_slice(resid.as_slice());
        Ok(())
    }

    /// The residual |F_before(x_i) − y_i| of each stored sample under the mean net as it
    /// was when the sample arrived (`out × N`, raw units); NaN for samples that arrived
    /// before the first training, until that training fills them.
    pub fn prequential_residuals(&self) -> DMatrix<f64> {
        DMatrix::from_column_slice(self.out_dim, self.num_samples(), &self.preq_resid)
    }

    /// The stored samples as `(in × N, out × N)`.
    pub fn samples(&self) -> (DMatrix<f64>, DMatrix<f64>) {
        let n = self.num_samples();
        (
            DMatrix::from_column_slice(self.in_dim, n, &self.data_x),
            DMatrix::from_column_slice(self.out_dim, n, &self.data_y),
        )
    }

    /// Deterministic mean prediction F(x) for raw inputs (`in × n`).
    pub fn predict_mean_deterministic(&self, x: &DMatrix<f64>) -> Result<DMatrix<f64>, ModelError> {
        self.ensure_ready()?;
        let g = GaussianBatch::deterministic(x.clone());
        let (mu, _) = self.normalise_inputs(&g)?;
        let mut y = self.mean_net.forward(&mu);
        if let Some(w) = self.linear_part() {
            y += linear::apply(&w, &mu);
        }
        Ok(self.denormalise_mean(&y))
    }

    /// Deterministic error-net prediction ΔF(x) for raw inputs (`in × n`; raw output
    /// units, the predicted standard deviation of the noise around F(x)).
    pub fn predict_error_deterministic(
        &self,
        x: &DMatrix<f64>,
    ) -> Result<DMatrix<f64>, ModelError> {
        self.ensure_ready()?;
        let g = GaussianBatch::deterministic(x.clone());
        let (mu, _) = self.normalise_inputs(&g)?;
        let mut e = self.err_net.forward(&mu);
        for mut col in e.column_iter_mut() {
            for j in 0..self.out_dim {
                col[j] *= self.norm_y.std[j];
            }
        }
        Ok(e)
    }

    /// Serialises the model with its samples (for the learner's checkpoints).
    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        io::encode(ModelKind::Nn, self.in_dim, self.out_dim, self)
    }

    /// Serialises the model without its samples (what a planner needs); the decoded model
    /// predicts identically but has no data to retrain on.
    pub fn to_bytes_without_data(&self) -> Result<Vec<u8>, ModelError> {
        let mut c = self.clone();
        c.data_x.clear();
        c.data_y.clear();
        c.preq_resid.clear();
        io::encode(ModelKind::Nn, self.in_dim, self.out_dim, &c)
    }

    /// Serialises the model with its samples but without the optimisers' moving averages
    /// (two thirds of an Adam checkpoint): it predicts identically, and its next retrain
    /// starts the optimisers afresh (so it trains differently from the full checkpoint).
    pub fn to_bytes_without_optimizer_state(&self) -> Result<Vec<u8>, ModelError> {
        let mut c = self.clone();
        c.opt_mean = OptimizerState::empty(c.opt_mean.config);
        c.opt_err = OptimizerState::empty(c.opt_err.config);
        for o in &mut c.fold_opts {
            *o = OptimizerState::empty(o.config);
        }
        io::encode(ModelKind::Nn, self.in_dim, self.out_dim, &c)
    }

    /// Decodes and validates a model written by [`to_bytes`](Self::to_bytes) (of this
    /// format: an older file is refused with an error naming its version).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        let (h, mut m): (io::Header, Self) = io::decode(bytes, ModelKind::Nn)?;
        m.check_decoded(h)?;
        m.mean_net.refresh();
        m.err_net.refresh();
        for net in &mut m.fold_nets {
            net.refresh();
        }
        m.uid = new_uid();
        Ok(m)
    }

    file_methods!();

    fn check_decoded(&self, h: io::Header) -> Result<(), ModelError> {
        let c = |s: String| ModelError::Corrupt(s);
        if (h.in_dim, h.out_dim) != (self.in_dim, self.out_dim) {
            return Err(h.dims_error(self.in_dim, self.out_dim));
        }
        self.config
            .validate()
            .map_err(|e| c(format!("config: {e}")))?;
        for (name, net) in [("mean net", &self.mean_net), ("error net", &self.err_net)] {
            net.validate().map_err(|e| c(format!("{name}: {e}")))?;
            let mut want = vec![self.in_dim];
            want.extend(&self.config.hidden);
            want.push(self.out_dim);
            if net.sizes() != want.as_slice() {
                return Err(c(format!(
                    "{name} has sizes {:?}, config says {want:?}",
                    net.sizes()
                )));
            }
        }
        if !self.data_x.len().is_multiple_of(self.in_dim)
            || !self.data_y.len().is_multiple_of(self.out_dim)
            || self.data_x.len() / self.in_dim != self.data_y.len() / self.out_dim
        {
            return Err(c("sample arrays have inconsistent lengths".into()));
        }
        if self.preq_resid.len() != self.data_y.len() {
            return Err(c(format!(
                "{} prequential residuals for {} sample outputs",
                self.preq_resid.len(),
                self.data_y.len()
            )));
        }
        // NaN marks a sample that arrived before the first training; any training fills it.
        if self
            .preq_resid
            .iter()
            .any(|r| !((r.is_nan() && self.num_train == 0) || (r.is_finite() && *r >= 0.0)))
        {
            return Err(c("prequential residuals are malformed".into()));
        }
        if self.norm_x.mean.len() != self.in_dim
            || self.norm_x.std.len() != self.in_dim
            || self.norm_y.mean.len() != self.out_dim
            || self.norm_y.std.len() != self.out_dim
            || self.norm_x.mean.iter().chain(&self.norm_y.mean).any(|m| !m.is_finite())
            // An input scale may be infinite (an input that never varied), not an output's.
            || self.norm_x.std.iter().any(|s| s.is_nan() || *s <= 0.0)
            || self.norm_y.std.iter().any(|s| !s.is_finite() || *s <= 0.0)
        {
            return Err(c("standardisation statistics are malformed".into()));
        }
        let want_folds = if self.config.error_targets == ErrorTargets::CrossValidated {
            error_model::FOLDS
        } else {
            0
        };
        if self.fold_nets.len() != want_folds
            || self.fold_opts.len() != want_folds
            || self
                .fold_nets
                .iter()
                .zip(&self.fold_opts)
                .any(|(net, opt)| {
                    net.validate().is_err()
                        || net.sizes() != self.mean_net.sizes()
                        || !(opt.is_empty() || opt.fits(&net.param_lens()))
                })
        {
            return Err(c(format!(
                "{} fold nets for error targets {}, or one is malformed",
                self.fold_nets.len(),
                self.config.error_targets
            )));
        }
        let fold_linear = if self.config.linear_ridge.is_some() {
            self.out_dim * (self.in_dim + 1)
        } else {
            0
        };
        if self.fold_fits.len() != self.fold_nets.len()
            || self.fold_fits.iter().flatten().any(|w| {
                !(w.len() == fold_linear || w.is_empty()) || w.iter().any(|v| !v.is_finite())
            })
        {
            return Err(c(format!(
                "{} fold fits for {} fold nets, or one is malformed",
                self.fold_fits.len(),
                self.fold_nets.len()
            )));
        }
        let want_linear = if self.config.linear_ridge.is_some() && self.num_train > 0 {
            self.out_dim * (self.in_dim + 1)
        } else {
            0
        };
        if self.linear.len() != want_linear || self.linear.iter().any(|v| !v.is_finite()) {
            return Err(c(format!(
                "linear part of {} values, {want_linear} expected, or not finite",
                self.linear.len()
            )));
        }
        let fits = |o: &OptimizerState, net: &Mlp| o.is_empty() || o.fits(&net.param_lens());
        if !fits(&self.opt_mean, &self.mean_net) || !fits(&self.opt_err, &self.err_net) {
            return Err(c("optimiser state does not fit the networks".into()));
        }
        Ok(())
    }

    /// The fitted linear part `[A b]`, if the model has one.
    fn linear_part(&self) -> Option<DMatrix<f64>> {
        (!self.linear.is_empty())
            .then(|| DMatrix::from_column_slice(self.out_dim, self.in_dim + 1, &self.linear))
    }

    fn ensure_ready(&self) -> Result<(), ModelError> {
        if self.num_train == 0 {
            return Err(ModelError::NotTrained(format!(
                "NN has {} samples and was never trained (needs {})",
                self.num_samples(),
                self.config.min_samples
            )));
        }
        Ok(())
    }

    /// Raw inputs → normalised mean and covariance.
    fn normalise_inputs(
        &self,
        inputs: &GaussianBatch,
    ) -> Result<(DMatrix<f64>, BatchCov), ModelError> {
        inputs.check(self.in_dim)?;
        let (xm, xs) = (&self.norm_x.mean, &self.norm_x.std);
        let mut mu = inputs.mean.clone();
        for mut col in mu.column_iter_mut() {
            for j in 0..self.in_dim {
                col[j] = (col[j] - xm[j]) / xs[j];
            }
        }
        let cov = match &inputs.cov {
            BatchCov::Zero => BatchCov::Zero,
            BatchCov::Diagonal(v) => {
                let mut v = v.clone();
                for mut col in v.column_iter_mut() {
                    for j in 0..self.in_dim {
                        col[j] /= xs[j] * xs[j];
                    }
                }
                BatchCov::Diagonal(v)
            }
            BatchCov::Full(list) => BatchCov::Full(
                list.iter()
                    .map(|s| {
                        DMatrix::from_fn(self.in_dim, self.in_dim, |r, c| {
                            s[(r, c)] / (xs[r] * xs[c])
                        })
                    })
                    .collect(),
            ),
        };
        Ok((mu, cov))
    }

    fn denormalise_mean(&self, y: &DMatrix<f64>) -> DMatrix<f64> {
        let (ym, ys) = (&self.norm_y.mean, &self.norm_y.std);
        let mut y = y.clone();
        for mut col in y.column_iter_mut() {
            for j in 0..self.out_dim {
                col[j] = col[j] * ys[j] + ym[j];
            }
        }
        y
    }

    fn forward_impl(
        &self,
        inputs: &GaussianBatch,
        record: bool,
    ) -> Result<(PredictionBatch, Option<NnTape>), ModelError> {
        self.ensure_ready()?;
        let (mu, cov) = self.normalise_inputs(inputs)?;
        let prop = propagation::propagate(
            &self.mean_net,
            self.config.propagation,
            &mu,
            &cov,
            self.config.special,
            record.then_some(self.config.gradient),
        );
        let mut prop_mean = prop.mean;
        let mut covs = prop.cov;
        if let Some(w) = self.linear_part() {
            // The mean net fits what the least-squares line leaves, which is uncorrelated
            // with linear functions of the input over the data: the two parts' covariances
            // add.
            prop_mean += linear::apply(&w, &mu);
            linear::add_covariance(&w, &cov, &mut covs);
        }
        let err = self.error_part(mu, &cov, record);
        let mean = self.denormalise_mean(&prop_mean);
        let ys = &self.norm_y.std;
        for (i, c) in covs.iter_mut().enumerate() {
            for j in 0..self.out_dim {
                c[(j, j)] += err.var[(j, i)];
            }
            for j in 0..self.out_dim {
                for k in 0..self.out_dim {
                    c[(j, k)] *= ys[j] * ys[k];
                }
            }
        }
        if mean.iter().any(|x| !x.is_finite())
            || covs.iter().any(|c| c.iter().any(|x| !x.is_finite()))
        {
            return Err(ModelError::Numerical("NN prediction is not finite".into()));
        }
        let tape = prop.tape.map(|mean| NnTape {
            uid: self.uid,
            version: self.num_train,
            n: err.mu.ncols(),
            mean,
            err,
        });
        Ok((PredictionBatch { mean, cov: covs }, tape))
    }

    /// The error net's contribution to the covariance for normalised inputs.
    fn error_part(&self, mu: DMatrix<f64>, cov: &BatchCov, record: bool) -> ErrorPart {
        let factor = self.error_variance_factor();
        let mut part = match self.config.error_term {
            ErrorTerm::AtMean => {
                let e = self.err_net.forward(&mu);
                ErrorPart {
                    var: e.map(|x| factor * x * x),
                    mean: e,
                    mu,
                    tape: None,
                    spread: Vec::new(),
                }
            }
            ErrorTerm::Expected => {
                let p = propagation::propagate(
                    &self.err_net,
                    self.config.propagation,
                    &mu,
                    cov,
                    self.config.special,
                    record.then_some(GradientMode::Exact),
                );
                let var = DMatrix::from_fn(self.out_dim, mu.ncols(), |j, i| {
                    factor * (p.mean[(j, i)] * p.mean[(j, i)] + p.cov[i][(j, j)])
                });
                ErrorPart {
                    var,
                    mean: p.mean,
                    mu,
                    tape: p.tape,
                    spread: Vec::new(),
                }
            }
        };
        if self.config.disagreement > 0.0 {
            self.add_disagreement(&mut part);
        }
        part
    }

    /// The factor on the error net's squared output that gives the predicted variance.
    fn error_variance_factor(&self) -> f64 {
        self.config
            .error_calibration
            .variance_factor(self.config.error_neg_weight)
    }

    /// Each trained fold net's prediction at the normalised input means, with its
    /// linear part.
    fn fold_predictions(&self, mu: &DMatrix<f64>) -> Vec<(usize, DMatrix<f64>)> {
        self.fold_fits
            .iter()
            .enumerate()
            .filter_map(|(j, fit)| {
                let w = fit.as_ref()?;
                let mut f = self.fold_nets[j].forward(mu);
                if !w.is_empty() {
                    let w = DMatrix::from_column_slice(self.out_dim, self.in_dim + 1, w);
                    f += linear::apply(&w, mu);
                }
                Some((j, f))
            })
            .collect()
    }

    /// `(K−1)/K` of the delete-a-group jackknife, times the configured weight.
    fn disagreement_scale(&self, k: usize) -> f64 {
        self.config.disagreement * (k as f64 - 1.0) / k as f64
    }

    /// Adds the fold nets' disagreement to the variance (with fewer than two trained
    /// fold nets there is nothing to compare, and nothing is added).
    fn add_disagreement(&self, part: &mut ErrorPart) {
        let preds = self.fold_predictions(&part.mu);
        let k = preds.len();
        if k < 2 {
            return;
        }
        let mut centre = DMatrix::zeros(self.out_dim, part.mu.ncols());
        for (_, f) in &preds {
            centre += f;
        }
        centre /= k as f64;
        let scale = self.disagreement_scale(k);
        part.spread = preds
            .into_iter()
            .map(|(j, f)| {
                let d = f - &centre;
                part.var += d.map(|x| scale * x * x);
                (j, d)
            })
            .collect();
    }

    /// ∂f/∂(normalised μ) of the disagreement term from the adjoints of the covariance's
    /// diagonal (`out × n`): Σⱼ 2c (∂fⱼ/∂μ)ᵀ (diag ⊙ dⱼ), as Σⱼ dⱼ = 0 drops f̄'s part.
    fn disagreement_backward(&self, err: &ErrorPart, diag: &DMatrix<f64>) -> DMatrix<f64> {
        let mut g = DMatrix::zeros(self.in_dim, diag.ncols());
        let scale = 2.0 * self.disagreement_scale(err.spread.len());
        for (j, d) in &err.spread {
            let seed = d.component_mul(diag) * scale;
            let net = &self.fold_nets[*j];
            let det = net.propagate(
                &err.mu,
                &BatchCov::Zero,
                self.config.special,
                Some(GradientMode::Exact),
            );
            if let Some(t) = det.tape {
                g += net.vjp(&t, &seed);
            }
            if let Some(w) = self.fold_fits[*j].as_ref().filter(|w| !w.is_empty()) {
                let w = DMatrix::from_column_slice(self.out_dim, self.in_dim + 1, w);
                g += linear::a(&w).transpose() * &seed;
            }
        }
        g
    }

    /// The NN tape behind `tape`, if it was recorded by this model as it is now.
    fn own_tape<'a>(&self, tape: &'a ModelTape) -> Result<&'a NnTape, ModelError> {
        let t = tape.downcast::<NnTape>()?;
        if t.uid != self.uid || t.version != self.num_train {
            return Err(ModelError::ForeignTape);
        }
        Ok(t)
    }

    /// The error term's adjoints: ∂f/∂(normalised μ, Σ) from the adjoints of the
    /// covariance's diagonal, `diag` (`out × n`, normalised units).
    fn error_backward(
        &self,
        err: &ErrorPart,
        diag: &DMatrix<f64>,
    ) -> Result<InputAdjoint, ModelError> {
        let own = diag * self.error_variance_factor();
        let e_bar = err.mean.component_mul(&own) * 2.0;
        let mut adj = match &err.tape {
            None => {
                let det = self.err_net.propagate(
                    &err.mu,
                    &BatchCov::Zero,
                    self.config.special,
                    Some(GradientMode::Exact),
                );
                let t = det
                    .tape
                    .ok_or_else(|| ModelError::Numerical("no error-net tape".into()))?;
                let d = self.in_dim;
                InputAdjoint {
                    mean: self.err_net.vjp(&t, &e_bar),
                    cov: vec![DMatrix::zeros(d, d); diag.ncols()],
                }
            }
            Some(t) => {
                let g: Vec<DMatrix<f64>> = own
                    .column_iter()
                    .map(|c| DMatrix::from_diagonal(&c.into_owned()))
                    .collect();
                propagation::backward(&self.err_net, t, OutputAdjoint::of_moments(&e_bar, &g))?
            }
        };
        if !err.spread.is_empty() {
            adj.mean += self.disagreement_backward(err, diag);
        }
        Ok(adj)
    }

    /// The error net's targets (normalised) given the in-sample residuals (normalised);
    /// fills the prequential residuals of samples that arrived before the first training.
    fn error_targets(&mut self, in_sample: DMatrix<f64>) -> DMatrix<f64> {
        let ys = &self.norm_y.std;
        if self.preq_resid.iter().any(|r| r.is_nan()) {
            let mut raw = in_sample.clone();
            for mut col in raw.column_iter_mut() {
                for j in 0..self.out_dim {
                    col[j] *= ys[j];
                }
            }
            error_model::fill_unpredicted(
                &mut self.preq_resid,
                &self.data_y,
                self.out_dim,
                raw.as_slice(),
            );
        }
        if self.config.error_targets == ErrorTargets::InSample {
            return in_sample;
        }
        let mut preq = self.prequential_residuals();
        for mut col in preq.column_iter_mut() {
            for j in 0..self.out_dim {
                col[j] /= ys[j];
            }
        }
        error_model::targets(self.config.error_targets, in_sample, &preq)
    }

    /// Mean absolute error (raw units) of the fold nets on the samples of their own
    /// folds and on their training samples.
    #[cfg(test)]
    pub(crate) fn fold_net_errors(&self) -> (f64, f64) {
        let n = self.num_samples();
        let x = DMatrix::from_fn(self.in_dim, n, |r, c| {
            (self.data_x[c * self.in_dim + r] - self.norm_x.mean[r]) / self.norm_x.std[r]
        });
        let folds = self.fold_nets.len();
        let (mut held, mut seen) = (0.0, 0.0);
        for (j, net) in self.fold_nets.iter().enumerate() {
            let f = net.forward(&x);
            let (mut h, mut t) = (Vec::new(), Vec::new());
            for i in 0..n {
                let e: f64 = (0..self.out_dim)
                    .map(|o| {
                        let pred = f[(o, i)] * self.norm_y.std[o] + self.norm_y.mean[o];
                        (pred - self.data_y[i * self.out_dim + o]).abs()
                    })
                    .sum();
                if i % folds == j { h.push(e) } else { t.push(e) }
            }
            held += h.iter().sum::<f64>() / h.len().max(1) as f64;
            seen += t.iter().sum::<f64>() / t.len().max(1) as f64;
        }
        (held, seen)
    }

    /// Trains every fold net on the samples outside its fold and writes each sample's
    /// residual under the net of its fold into `target` (normalised units; a fold with
    /// nothing to train on keeps the values already there).
    fn fold_residuals(
        &mut self,
        x: &DMatrix<f64>,
        y: &DMatrix<f64>,
        target: &mut DMatrix<f64>,
    ) -> Result<(), ModelError> {
        let n = x.ncols();
        let folds = self.fold_nets.len();
        let mut rng = StdRng::seed_from_u64(
            self.config.seed ^ FOLD_SEED.wrapping_mul(self.num_train + 0x1_0000),
        );
        for j in 0..folds {
            let held: Vec<usize> = (0..n).filter(|i| i % folds == j).collect();
            let train: Vec<usize> = (0..n).filter(|i| i % folds != j).collect();
            if held.is_empty() || train.is_empty() {
                continue;
            }
            let xt = x.select_columns(&train);
            let (yt, w) = linear::split(&xt, y.select_columns(&train), self.config.linear_ridge)?;
            self.fold_nets[j].train(
                &xt,
                &yt,
                &self.config.train_mean,
                Loss::Squared,
                &mut self.fold_opts[j],
                &mut rng,
            )?;
            let xh = x.select_columns(&held);
            let mut pred = self.fold_nets[j].forward(&xh);
            if let Some(w) = &w {
                pred += linear::apply(w, &xh);
            }
            self.fold_fits[j] = Some(w.map(|w| w.as_slice().to_vec()).unwrap_or_default());
            let r = (pred - y.select_columns(&held)).abs();
            for (c, &i) in held.iter().enumerate() {
                target.set_column(i, &r.column(c));
            }
        }
        Ok(())
    }

    fn retrain_impl(&mut self) -> Result<TrainReport, ModelError> {
        let n = self.num_samples();
        if n < self.config.min_samples.max(1) {
            return Ok(TrainReport {
                samples: n,
                trained: false,
                ..TrainReport::default()
            });
        }
        // Standardisation from all data; warm start keeps the raw-unit function intact.
        if self.config.standardize {
            let nx = Affine::from_data(&self.data_x, self.in_dim, self.config.std_floor, true);
            let ny = Affine::from_data(&self.data_y, self.out_dim, self.config.std_floor, false);
            if self.num_train > 0 {
                let (ox, oy) = (&self.norm_x, &self.norm_y);
                self.mean_net.restandardise(
                    (&ox.mean, &ox.std),
                    (&nx.mean, &nx.std),
                    (&oy.mean, &oy.std),
                    (&ny.mean, &ny.std),
                    true,
                );
                self.err_net.restandardise(
                    (&ox.mean, &ox.std),
                    (&nx.mean, &nx.std),
                    (&oy.mean, &oy.std),
                    (&ny.mean, &ny.std),
                    false,
                );
                for net in &mut self.fold_nets {
                    net.restandardise(
                        (&ox.mean, &ox.std),
                        (&nx.mean, &nx.std),
                        (&oy.mean, &oy.std),
                        (&ny.mean, &ny.std),
                        true,
                    );
                }
            }
            self.norm_x = nx;
            self.norm_y = ny;
        }
        let mut x = DMatrix::from_column_slice(self.in_dim, n, &self.data_x);
        let mut y = DMatrix::from_column_slice(self.out_dim, n, &self.data_y);
        for mut col in x.column_iter_mut() {
            for j in 0..self.in_dim {
                col[j] = (col[j] - self.norm_x.mean[j]) / self.norm_x.std[j];
            }
        }
        for mut col in y.column_iter_mut() {
            for j in 0..self.out_dim {
                col[j] = (col[j] - self.norm_y.mean[j]) / self.norm_y.std[j];
            }
        }
        let mut rng = StdRng::seed_from_u64(
            self.config
                .seed
                .wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(self.num_train + 1)),
        );
        // With a linear part, the nets learn what the ridge line of their training
        // samples leaves.
        let (y_res, w) = linear::split(&x, y.clone(), self.config.linear_ridge)?;
        let mean_stats: NetTrainStats = self.mean_net.train(
            &x,
            &y_res,
            &self.config.train_mean,
            Loss::Squared,
            &mut self.opt_mean,
            &mut rng,
        )?;
        self.linear = w.map(|w| w.as_slice().to_vec()).unwrap_or_default();
        let in_sample = (self.mean_net.forward(&x) - &y_res).abs();
        let mut target = self.error_targets(in_sample);
        if self.config.error_targets == ErrorTargets::CrossValidated {
            self.fold_residuals(&x, &y, &mut target)?;
        }
        let err_stats = self.err_net.train(
            &x,
            &target,
            &self.config.train_err,
            Loss::Asymmetric {
                neg_weight: self.config.error_neg_weight,
            },
            &mut self.opt_err,
            &mut rng,
        )?;
        self.num_train += 1;
        self.trained_on = n;
        Ok(TrainReport {
            samples: n,
            trained: true,
            mean: mean_stats,
            error: err_stats,
        })
    }
}

pub(crate) fn check_samples(
    in_dim: usize,
    out_dim: usize,
    x: &DMatrix<f64>,
    y: &DMatrix<f64>,
) -> Result<(), ModelError> {
    if x.nrows() != in_dim {
        return Err(ModelError::Dimension {
            what: "sample input",
            expected: in_dim,
            got: x.nrows(),
        });
    }
    if y.nrows() != out_dim {
        return Err(ModelError::Dimension {
            what: "sample output",
            expected: out_dim,
            got: y.nrows(),
        });
    }
    if x.ncols() != y.ncols() {
        return Err(ModelError::Dimension {
            what: "number of sample outputs",
            expected: x.ncols(),
            got: y.ncols(),
        });
    }
    if x.iter().chain(y.iter()).any(|v| !v.is_finite()) {
        return Err(ModelError::Invalid {
            what: "sample",
            why: "non-finite value".into(),
        });
    }
    Ok(())
}

impl StochasticModel for StochasticNn {
    fn input_dim(&self) -> usize {
        self.in_dim
    }

    fn output_dim(&self) -> usize {
        self.out_dim
    }

    fn is_predictable(&self) -> bool {
        self.num_train > 0
    }

    fn predict(&self, inputs: &GaussianBatch) -> Result<PredictionBatch, ModelError> {
        Ok(self.forward_impl(inputs, false)?.0)
    }

    fn predict_with_tape(
        &self,
        inputs: &GaussianBatch,
    ) -> Result<(PredictionBatch, ModelTape), ModelError> {
        let (p, t) = self.forward_impl(inputs, true)?;
        let t = t.ok_or_else(|| ModelError::Numerical("no tape recorded".into()))?;
        Ok((p, ModelTape(Box::new(t))))
    }

    fn vjp_mean(
        &self,
        tape: &ModelTape,
        out_grad: &DMatrix<f64>,
    ) -> Result<DMatrix<f64>, ModelError> {
        let t = self.own_tape(tape)?;
        check_grad("output gradient", self.out_dim, t.n, out_grad)?;
        let g = self.output_grad_to_normalised(out_grad);
        let mut r = match &t.mean {
            NetTape::Diagonal(pt) => self.mean_net.vjp(pt, &g),
            other => propagation::backward(&self.mean_net, other, OutputAdjoint::of_mean(&g))?.mean,
        };
        if let Some(w) = self.linear_part() {
            r += linear::a(&w).transpose() * &g;
        }
        for mut col in r.column_iter_mut() {
            for j in 0..self.in_dim {
                col[j] /= self.norm_x.std[j];
            }
        }
        if r.iter().any(|x| !x.is_finite()) {
            return Err(ModelError::Numerical("NN gradient is not finite".into()));
        }
        Ok(r)
    }

    fn exact_moment_gradients(&self) -> bool {
        // The mean-path-only gradient is an option of the diagonal mode alone.
        self.config.gradient == GradientMode::Exact
            || self.config.propagation != PropagationMode::Diagonal
    }

    fn vjp_moments(
        &self,
        tape: &ModelTape,
        output: OutputAdjoint<'_>,
    ) -> Result<InputAdjoint, ModelError> {
        let t = self.own_tape(tape)?;
        check_grad("output mean gradient", self.out_dim, t.n, output.mean)?;
        let g = self.output_grad_to_normalised(output.mean);
        let gs = match output.cov {
            Some(list) => Some(self.cov_grads_to_normalised(list, t.n)?),
            None => None,
        };
        let output = OutputAdjoint {
            mean: &g,
            cov: gs.as_deref(),
        };
        let mut adj = propagation::backward(&self.mean_net, &t.mean, output)?;
        if let Some(w) = self.linear_part() {
            let a = linear::a(&w);
            adj.mean += a.transpose() * &g;
            if let Some(gs) = &gs {
                for (c, gc) in adj.cov.iter_mut().zip(gs) {
                    *c += a.transpose() * gc * &a;
                }
            }
        }
        if let Some(gs) = &gs {
            let diag = DMatrix::from_fn(self.out_dim, t.n, |j, i| gs[i][(j, j)]);
            let e = self.error_backward(&t.err, &diag)?;
            adj.mean += e.mean;
            for (a, b) in adj.cov.iter_mut().zip(e.cov) {
                *a += b;
            }
        }
        let xs = &self.norm_x.std;
        for mut col in adj.mean.column_iter_mut() {
            for j in 0..self.in_dim {
                col[j] /= xs[j];
            }
        }
        for c in &mut adj.cov {
            for j in 0..self.in_dim {
                for k in 0..self.in_dim {
                    c[(j, k)] /= xs[j] * xs[k];
                }
            }
        }
        if adj
            .mean
            .iter()
            .chain(adj.cov.iter().flatten())
            .any(|x| !x.is_finite())
        {
            return Err(ModelError::Numerical(
                "NN moment gradient is not finite".into(),
            ));
        }
        Ok(adj)
    }
}

impl StochasticNn {
    /// ∂f/∂E[y] in raw units → normalised output units.
    fn output_grad_to_normalised(&self, g: &DMatrix<f64>) -> DMatrix<f64> {
        let mut g = g.clone();
        for mut col in g.column_iter_mut() {
            for j in 0..self.out_dim {
                col[j] *= self.norm_y.std[j];
            }
        }
        g
    }

    /// ∂f/∂Cov[y] in raw units → normalised, symmetrised.
    fn cov_grads_to_normalised(
        &self,
        list: &[DMatrix<f64>],
        n: usize,
    ) -> Result<Vec<DMatrix<f64>>, ModelError> {
        if list.len() != n {
            return Err(ModelError::Dimension {
                what: "number of output covariance gradients",
                expected: n,
                got: list.len(),
            });
        }
        let ys = &self.norm_y.std;
        list.iter()
            .map(|g| {
                if g.shape() != (self.out_dim, self.out_dim) {
                    return Err(ModelError::Dimension {
                        what: "output covariance gradient size",
                        expected: self.out_dim,
                        got: g.nrows(),
                    });
                }
                Ok(DMatrix::from_fn(self.out_dim, self.out_dim, |j, k| {
                    0.5 * (g[(j, k)] + g[(k, j)]) * ys[j] * ys[k]
                }))
            })
            .collect()
    }
}

/// Checks the shape of an output gradient (`rows × cols`).
fn check_grad(
    what: &'static str,
    rows: usize,
    cols: usize,
    g: &DMatrix<f64>,
) -> Result<(), ModelError> {
    if g.nrows() != rows {
        return Err(ModelError::Dimension {
            what,
            expected: rows,
            got: g.nrows(),
        });
    }
    if g.ncols() != cols {
        return Err(ModelError::Dimension {
            what,
            expected: cols,
            got: g.ncols(),
        });
    }
    Ok(())
}

impl OnlineModel for StochasticNn {
    fn add_sample(&mut self, x: &[f64], y: &[f64]) -> Result<(), ModelError> {
        self.add_samples(
            &DMatrix::from_column_slice(x.len(), 1, x),
            &DMatrix::from_column_slice(y.len(), 1, y),
        )
    }

    fn retrain(&mut self) -> Result<TrainReport, ModelError> {
        self.retrain_impl()
    }

    fn num_samples(&self) -> usize {
        self.data_x.len() / self.in_dim
    }

    fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        StochasticNn::to_bytes(self)
    }
}
