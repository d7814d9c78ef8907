//! Normalised action coordinates `u = (a − lower)/(upper − lower)` in `[0, 1]`, in which
//! the planner works so that step sizes and tolerances do not depend on action units.

use crate::eval::Evaluator;
use nalgebra::{DMatrix, DVector};

/// The box of a plan's parameters and the maps between it and the unit box.
#[derive(Debug, Clone)]
pub(crate) struct UnitBox {
    lo: DVector<f64>,
    hi: DVector<f64>,
    width: DVector<f64>,
}

impl UnitBox {
    pub(crate) fn new(evaluator: &Evaluator<'_>) -> Self {
        let (lo, hi) = evaluator.param_bounds();
        let width = &hi - &lo;
        Self { lo, hi, width }
    }

    /// Number of parameters.
    pub(crate) fn dim(&self) -> usize {
        self.lo.len()
    }

    /// `upper − lower` per parameter (0 for a fixed one).
    pub(crate) fn width(&self) -> &DVector<f64> {
        &self.width
    }

    /// The plan parameters of unit points, one per column.
    pub(crate) fn to_params(&self, us: &[&DVector<f64>]) -> DMatrix<f64> {
        DMatrix::from_fn(self.dim(), us.len(), |i, j| {
            (self.lo[i] + self.width[i] * us[j][i]).clamp(self.lo[i], self.hi[i])
        })
    }

    /// The unit point of column `j` of `params` (clipped into the box).
    pub(crate) fn to_unit(&self, params: &DMatrix<f64>, j: usize) -> DVector<f64> {
        DVector::from_fn(self.dim(), |i, _| {
            if self.width[i] > 0.0 {
                ((params[(i, j)] - self.lo[i]) / self.width[i]).clamp(0.0, 1.0)
            } else {
                0.0
            }
        })
    }

    /// Column `j` of a parameter gradient in unit coordinates.
    pub(crate) fn unit_grad(&self, g: &DMatrix<f64>, j: usize) -> DVector<f64> {
        DVector::from_fn(self.dim(), |i, _| g[(i, j)] * self.width[i])
    }
}
