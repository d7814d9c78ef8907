//! Stochastic models of sub-task dynamics: the `StochasticModel` trait that the planner
//! speaks, the stochastic neural network with an error model (ARCHITECTURE.md, “Stochastic network”) and the
//! locally weighted regression baseline (ARCHITECTURE.md, “Locally weighted regression”).
//!
//! Batches are column-major: a batch of `n` inputs of dimension `d` is a `d × n` matrix,
//! one input per column, so that a layer is a single `W · X` product.
//!
//! Files: `special` (fast erfc/exp, ReLU moments), `gemm` (strided matrix products),
//! `mlp` (the network: training step, the paper's diagonal moment propagation, VJP),
//! `propagation` (the propagation modes, their reverse passes, bivariate integrals),
//! `monte_carlo` (reference moments to measure the modes against), `train` (optimisers,
//! schedules, stopping rule), `error_model` (what the error net is trained on), `nn`
//! (the stochastic NN), `lwr` (the LWR baseline), `io`
//! (the checked file format), `calibration` (coverage of predicted intervals).
//!
//! ```
//! use nalgebra::DMatrix;
//! use tasklevel_models::{GaussianBatch, NnConfig, OnlineModel, StochasticModel, StochasticNn};
//! let mut nn = StochasticNn::new(1, 1, NnConfig::fast(7)).unwrap();
//! for i in 0..20 {
//!     let x = i as f64 / 10.0;
//!     nn.add_sample(&[x], &[2.0 * x]).unwrap();
//! }
//! nn.retrain().unwrap();
//! let input = GaussianBatch::deterministic(DMatrix::from_element(1, 1, 0.5));
//! let (pred, tape) = nn.predict_with_tape(&input).unwrap();
//! let grad = nn.vjp_mean(&tape, &DMatrix::from_element(1, 1, 1.0)).unwrap();
//! assert!((pred.mean[(0, 0)] - 1.0).abs() < 0.3 && grad[(0, 0)] > 0.0);
//! let back = StochasticNn::from_bytes(&nn.to_bytes().unwrap()).unwrap();
//! assert_eq!(back.predict(&input).unwrap(), nn.predict(&input).unwrap());
//! ```

#![warn(missing_docs)]

use nalgebra::{DMatrix, DVector};
use std::any::Any;

/// `Display` and `FromStr` for a config enum by its `name()` and `ALL` (the names used in
/// configs and on command lines).
macro_rules! named_enum_parsing {
    ($t:ty, $what:literal) => {
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }

        impl std::str::FromStr for $t {
            type Err = $crate::ModelError;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Self::ALL
                    .into_iter()
                    .find(|m| m.name() == s)
                    .ok_or_else(|| $crate::ModelError::Invalid {
                        what: $what,
                        why: format!(
                            "{s:?} is none of {}",
                            Self::ALL.map(|m| m.name()).join(", ")
                        ),
                    })
            }
        }
    };
}

/// `save` and `load` for a model type with `to_bytes` and `from_bytes`: its bytes in a
/// file, written atomically (via a temporary file) and read back through the checks.
macro_rules! file_methods {
    () => {
        /// Writes [`to_bytes`](Self::to_bytes) to a file (atomically, via a temporary file).
        pub fn save(&self, path: &std::path::Path) -> Result<(), $crate::ModelError> {
            $crate::io::write_file(path, &self.to_bytes()?)
        }

        /// Reads a file written by [`save`](Self::save).
        pub fn load(path: &std::path::Path) -> Result<Self, $crate::ModelError> {
            Self::from_bytes(&$crate::io::read_file(path)?)
        }
    };
}

pub mod calibration;
pub mod error_model;
pub mod gemm;
pub mod io;
pub mod linear;
pub mod lwr;
pub mod mlp;
pub mod monte_carlo;
pub mod nn;
pub mod propagation;
pub mod simd;
pub mod special;
pub mod train;

#[cfg(test)]
mod tests;

pub use calibration::Coverage;
pub use error_model::{ErrorCalibration, ErrorTargets};
pub use gemm::Precision;
pub use io::{Header, ModelKind};
pub use lwr::{Lwr, LwrConfig};
pub use mlp::GradientMode;
pub use nn::{NnConfig, StochasticNn};
pub use propagation::{ErrorTerm, InputAdjoint, OutputAdjoint, PropagationMode};
pub use special::SpecialFns;
pub use train::{Adam, NetTrainStats, OptimizerConfig, TrainConfig};

/// Covariance of a batch of Gaussian inputs.
#[derive(Debug, Clone, PartialEq)]
pub enum BatchCov {
    /// Deterministic inputs.
    Zero,
    /// Diagonal covariances: a `d × n` matrix of variances, one column per input.
    Diagonal(DMatrix<f64>),
    /// Full covariances: `n` matrices of `d × d`.
    Full(Vec<DMatrix<f64>>),
}

/// A batch of Gaussian inputs N(μ_i, Σ_i), i = 0..n.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianBatch {
    /// `d × n`, one mean per column.
    pub mean: DMatrix<f64>,
    /// Covariances matching `mean`.
    pub cov: BatchCov,
}

impl GaussianBatch {
    /// Checks the batch against a model of `in_dim` inputs: shapes, finite means,
    /// non-negative finite variances.
    pub fn check(&self, in_dim: usize) -> Result<(), ModelError> {
        if self.mean.nrows() != in_dim {
            return Err(ModelError::Dimension {
                what: "input mean",
                expected: in_dim,
                got: self.mean.nrows(),
            });
        }
        if self.mean.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::Invalid {
                what: "input mean",
                why: "non-finite value".into(),
            });
        }
        let n = self.mean.ncols();
        match &self.cov {
            BatchCov::Zero => {}
            BatchCov::Diagonal(v) => {
                if v.shape() != (in_dim, n) {
                    return Err(ModelError::Dimension {
                        what: "diagonal input variances (rows × cols)",
                        expected: in_dim * n,
                        got: v.nrows() * v.ncols(),
                    });
                }
                if v.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
                    return Err(ModelError::Invalid {
                        what: "input variance",
                        why: "negative or non-finite".into(),
                    });
                }
            }
            BatchCov::Full(list) => {
                if list.len() != n {
                    return Err(ModelError::Dimension {
                        what: "number of input covariances",
                        expected: n,
                        got: list.len(),
                    });
                }
                for s in list {
                    if s.shape() != (in_dim, in_dim) {
                        return Err(ModelError::Dimension {
                            what: "input covariance size",
                            expected: in_dim,
                            got: s.nrows(),
                        });
                    }
                    if s.iter().any(|x| !x.is_finite()) || (0..in_dim).any(|j| s[(j, j)] < 0.0) {
                        return Err(ModelError::Invalid {
                            what: "input covariance",
                            why: "non-finite value or negative variance".into(),
                        });
                    }
                }
            }
        }
        Ok(())
    }

    /// Deterministic inputs (zero covariance).
    pub fn deterministic(mean: DMatrix<f64>) -> Self {
        Self {
            mean,
            cov: BatchCov::Zero,
        }
    }

    /// Number of inputs in the batch.
    pub fn len(&self) -> usize {
        self.mean.ncols()
    }

    /// True when the batch holds no input.
    pub fn is_empty(&self) -> bool {
        self.mean.ncols() == 0
    }

    /// Dimension of each input.
    pub fn dim(&self) -> usize {
        self.mean.nrows()
    }
}

/// Predicted output distributions of a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictionBatch {
    /// `out × n`, `E[y_i]` per column.
    pub mean: DMatrix<f64>,
    /// `n` matrices of `out × out`, `Cov[y_i]`.
    pub cov: Vec<DMatrix<f64>>,
}

/// What a forward pass recorded so that a vector-Jacobian product can follow it.
/// Opaque to callers; each model stores its own intermediate values here.
pub struct ModelTape(pub Box<dyn Any + Send + Sync>);

impl ModelTape {
    /// The model's own tape type behind this tape, or [`ModelError::ForeignTape`] when
    /// another kind of model recorded it.
    pub fn downcast<T: Any>(&self) -> Result<&T, ModelError> {
        self.0.downcast_ref::<T>().ok_or(ModelError::ForeignTape)
    }
}

impl std::fmt::Debug for ModelTape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ModelTape(..)")
    }
}

/// Errors of the model library.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// An input or gradient had the wrong shape.
    #[error("dimension mismatch in {what}: expected {expected}, got {got}")]
    Dimension {
        /// Which value had the wrong shape, e.g. `"output gradient rows"`.
        what: &'static str,
        /// The size the model needs.
        expected: usize,
        /// The size given.
        got: usize,
    },
    /// A computation produced NaN or infinity.
    #[error("numerical failure: {0}")]
    Numerical(String),
    /// The model cannot predict yet (no or too few samples).
    #[error("model not trained: {0}")]
    NotTrained(String),
    /// A tape from another model kind or another forward pass was given.
    #[error("the tape does not belong to this model")]
    ForeignTape,
    /// Invalid configuration or training data.
    #[error("invalid {what}: {why}")]
    Invalid {
        /// What was refused, e.g. `"model dimension"`.
        what: &'static str,
        /// Why it was refused.
        why: String,
    },
    /// The model (or the mode it predicted in) does not offer this operation.
    #[error("not supported: {0}")]
    Unsupported(String),
    /// A serialized model could not be decoded or failed its checks.
    #[error("bad model file: {0}")]
    Corrupt(String),
    /// Reading or writing a model file failed.
    #[error("i/o error on {path}: {source}")]
    Io {
        /// The file (displayed path).
        path: String,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
}

/// A model of one sub-process, x_{n+1} = F(x_n, a_n) + noise, that can push a Gaussian
/// through itself. The planner uses nothing else.
pub trait StochasticModel: Send + Sync {
    /// Input dimension (state and action concatenated).
    fn input_dim(&self) -> usize;

    /// Output dimension.
    fn output_dim(&self) -> usize;

    /// Whether the model is trained enough to be used for planning.
    fn is_predictable(&self) -> bool;

    /// Predicts `E[y]` and `Cov[y]` for each input of the batch.
    fn predict(&self, inputs: &GaussianBatch) -> Result<PredictionBatch, ModelError>;

    /// Like [`predict`](Self::predict), and also records what
    /// [`vjp_mean`](Self::vjp_mean) needs.
    fn predict_with_tape(
        &self,
        inputs: &GaussianBatch,
    ) -> Result<(PredictionBatch, ModelTape), ModelError>;

    /// Vector-Jacobian product of the predicted mean with respect to the input mean:
    /// for each column i, `g_iᵀ ∂E[y_i]/∂μ_i`. `out_grad` is `out × n`; the result is
    /// `in × n`.
    fn vjp_mean(
        &self,
        tape: &ModelTape,
        out_grad: &DMatrix<f64>,
    ) -> Result<DMatrix<f64>, ModelError>;

    /// Reverse-mode derivatives of the predicted moments w.r.t. the input moments, for
    /// each column i of a scalar f with the given adjoints of the output moments:
    /// ∂f/∂μᵢ (`in × n`) and ∂f/∂Σᵢ (symmetric `in × in`, each entry its own
    /// variable; for diagonal input covariances the diagonal is ∂f/∂varianceᵢ). What the
    /// planner needs for exact gradients of `E[R]` through predicted covariances. Models
    /// without it answer [`ModelError::Unsupported`].
    fn vjp_moments(
        &self,
        tape: &ModelTape,
        output: OutputAdjoint<'_>,
    ) -> Result<InputAdjoint, ModelError> {
        let _ = (tape, output);
        Err(ModelError::Unsupported(
            "this model has no derivatives of its predicted moments".into(),
        ))
    }

    /// Whether [`vjp_moments`](Self::vjp_moments) answers and, with
    /// [`vjp_mean`](Self::vjp_mean), gives the exact derivatives of what
    /// [`predict`](Self::predict) returns (so that a planner needs no finite
    /// differences). Default false.
    fn exact_moment_gradients(&self) -> bool {
        false
    }

    /// Convenience for one input: `E[y]` and `Cov[y]` for N(mean, cov) (`cov`: `None` for a
    /// deterministic input, else the full `d × d` covariance).
    fn predict_one(
        &self,
        mean: &[f64],
        cov: Option<&DMatrix<f64>>,
    ) -> Result<(DVector<f64>, DMatrix<f64>), ModelError> {
        let batch = GaussianBatch {
            mean: DMatrix::from_column_slice(mean.len(), 1, mean),
            cov: match cov {
                None => BatchCov::Zero,
                Some(c) => BatchCov::Full(vec![c.clone()]),
            },
        };
        let mut p = self.predict(&batch)?;
        let c = p
            .cov
            .pop()
            .ok_or_else(|| ModelError::Numerical("empty prediction".into()))?;
        Ok((p.mean.column(0).into_owned(), c))
    }
}

/// What a retrain did.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct TrainReport {
    /// Samples the model holds.
    pub samples: usize,
    /// False when there were too few samples to train.
    pub trained: bool,
    /// Mean net (NN only).
    pub mean: NetTrainStats,
    /// Error net (NN only).
    pub error: NetTrainStats,
}

/// A model that learns online: add samples, retrain on all of them (warm started).
pub trait OnlineModel: StochasticModel {
    /// Stores one sample (raw units) without training.
    fn add_sample(&mut self, x: &[f64], y: &[f64]) -> Result<(), ModelError>;

    /// Retrains on all samples so far.
    fn retrain(&mut self) -> Result<TrainReport, ModelError>;

    /// Number of stored samples.
    fn num_samples(&self) -> usize;

    /// Serialises the model (with its samples) in the checked file format.
    fn to_bytes(&self) -> Result<Vec<u8>, ModelError>;

    /// The paper's protocol: add a sample, then retrain on everything.
    fn update(&mut self, x: &[f64], y: &[f64]) -> Result<TrainReport, ModelError> {
        self.add_sample(x, y)?;
        self.retrain()
    }
}

/// Either model, as decoded from a file of unknown kind.
#[derive(Debug, Clone)]
pub enum AnyModel {
    /// A stochastic neural network ([`ModelKind::Nn`]).
    Nn(Box<StochasticNn>),
    /// A locally weighted regression ([`ModelKind::Lwr`]).
    Lwr(Lwr),
}

impl AnyModel {
    /// Decodes a model file of either kind.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        match io::read_header(bytes)?.kind {
            ModelKind::Nn => Ok(Self::Nn(Box::new(StochasticNn::from_bytes(bytes)?))),
            ModelKind::Lwr => Ok(Self::Lwr(Lwr::from_bytes(bytes)?)),
        }
    }

    /// The model behind the planner's trait.
    pub fn as_model(&self) -> &dyn StochasticModel {
        match self {
            Self::Nn(m) => m.as_ref(),
            Self::Lwr(m) => m,
        }
    }

    /// The model behind the online-learning trait.
    pub fn as_online_mut(&mut self) -> &mut dyn OnlineModel {
        match self {
            Self::Nn(m) => m.as_mut(),
            Self::Lwr(m) => m,
        }
    }

    /// Sets the number format of a network's prediction products
    /// ([`StochasticNn::set_prediction_precision`]); LWR predicts in f64 always.
    pub fn set_prediction_precision(&mut self, precision: Precision) {
        if let Self::Nn(m) = self {
            m.set_prediction_precision(precision);
        }
    }

    /// Which kind it is.
    pub fn kind(&self) -> ModelKind {
        match self {
            Self::Nn(_) => ModelKind::Nn,
            Self::Lwr(_) => ModelKind::Lwr,
        }
    }

    /// Samples stored in the model.
    pub fn num_samples(&self) -> usize {
        match self {
            Self::Nn(m) => m.num_samples(),
            Self::Lwr(m) => m.num_samples(),
        }
    }

    /// The model file bytes (with the samples), which [`from_bytes`](Self::from_bytes)
    /// reads back.
    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        match self {
            Self::Nn(m) => m.to_bytes(),
            Self::Lwr(m) => m.to_bytes(),
        }
    }
}
