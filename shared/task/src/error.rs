//! Errors of the task crate.

use crate::NUM_STATES;

/// Errors of the task crate.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TaskError {
    /// A stage index outside `0..NUM_STATES`.
    #[error("stage index {0} out of range (0..{NUM_STATES})")]
    StageOutOfRange(usize),
    /// A raw observation or computed feature is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// A target outside [`crate::reward::MIN_TARGET`, 1].
    #[error("target {0} is not a fraction in [0.05, 1] (the amounts are states per target)")]
    BadTarget(f64),
    /// A vector has the wrong length.
    #[error("{what}: expected length {expected}, got {got}")]
    Dim {
        /// What was checked.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// An unknown feature-set name.
    #[error(
        "unknown feature set {0:?} (expected \"compact\", \"compact_collision\" or \"redundant\")"
    )]
    UnknownFeatureSet(String),
    /// A bound pair that is not finite with lo < hi, or a grasp range outside [0, 1].
    #[error("bounds.{name} = [{lo}, {hi}]: {why}")]
    BadBounds {
        /// Which bound (`grasp`, `pour_x`, `pour_z`, `shake_amplitude`, `shake_frequency`).
        name: &'static str,
        /// Lower bound given.
        lo: f64,
        /// Upper bound given.
        hi: f64,
        /// What is wrong.
        why: &'static str,
    },
    /// An action outside its bounds.
    #[error("action {index} of stage {stage} is {value}, outside [{lo}, {hi}]")]
    OutOfBounds {
        /// Sub-process index.
        stage: usize,
        /// Component index.
        index: usize,
        /// Value given.
        value: f64,
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
}
