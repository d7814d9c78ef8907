//! The error type of the planner library.

use tasklevel_models::ModelError;

/// Errors of chain construction, evaluation and planning. Numerical failures are
/// returned, never panicked.
#[derive(Debug, thiserror::Error)]
pub enum DdpError {
    /// The chain description is inconsistent (dimensions, missing pieces).
    #[error("invalid chain: {0}")]
    InvalidChain(String),
    /// A dimension did not match what the chain expects.
    #[error("dimension mismatch in {what}: expected {expected}, got {got}")]
    Dimension {
        /// Which value had the wrong size, e.g. `"upper bounds"`.
        what: &'static str,
        /// The size the chain needs.
        expected: usize,
        /// The size given.
        got: usize,
    },
    /// An argument or configuration value is not usable.
    #[error("invalid {what}: {why}")]
    Invalid {
        /// What was refused, e.g. `"bounds"`.
        what: &'static str,
        /// Why it was refused.
        why: String,
    },
    /// The stage to plan from does not exist.
    #[error("stage {stage} out of range: the chain has {n_stages} transitions")]
    StageOutOfRange {
        /// The stage index given.
        stage: usize,
        /// Number of transitions (sub-processes) of the chain.
        n_stages: usize,
    },
    /// No model has been set for a stage that the plan needs.
    #[error("stage {0} has no model")]
    MissingModel(usize),
    /// A stage's model reports that it cannot predict yet.
    #[error("stage {0} model is not predictable yet")]
    NotPredictable(usize),
    /// A model failed.
    #[error("model of stage {stage}: {source}")]
    Model {
        /// The stage whose model failed.
        stage: usize,
        /// The model's error.
        #[source]
        source: ModelError,
    },
    /// A computation produced NaN or infinity (or a non-positive-definite matrix).
    #[error("numerical failure: {0}")]
    Numerical(String),
}

impl DdpError {
    /// Refuses the `values` of `what` as invalid unless every one is finite.
    pub(crate) fn check_finite<'v>(
        what: &'static str,
        values: impl IntoIterator<Item = &'v f64>,
    ) -> Result<(), DdpError> {
        if values.into_iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(DdpError::Invalid {
                what,
                why: "non-finite value".into(),
            })
        }
    }
}
