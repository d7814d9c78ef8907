//! Rewards on stage states: the [`Reward`] trait and two implementations, a quadratic
//! reward with closed-form Gaussian expectation and a reward built from closures.

use crate::error::DdpError;
use crate::expectation::RewardMoments;
use nalgebra::{DMatrix, DVector};

/// A reward `R(x)` on one stage's state.
///
/// `value` and `gradient` are required. `hessian` is optional (the second-order
/// expectation falls back to finite differences of `gradient`). A reward whose
/// expectation under a Gaussian has a closed form (e.g. a quadratic) returns it from
/// `gaussian_moments`; [`ExpectationMethod::Auto`](crate::ExpectationMethod::Auto)
/// then uses it.
pub trait Reward: Send + Sync {
    /// Dimension of the state the reward takes.
    fn dim(&self) -> usize;

    /// `R(x)`.
    fn value(&self, x: &[f64]) -> f64;

    /// `∇R(x)`.
    fn gradient(&self, x: &[f64]) -> DVector<f64>;

    /// `∇²R(x)` where known analytically.
    fn hessian(&self, _x: &[f64]) -> Option<DMatrix<f64>> {
        None
    }

    /// Closed-form mean and variance of `R(x)` for `x ~ N(mean, cov)` and their
    /// gradients with respect to `mean` (at fixed `cov`) and `cov` (at fixed `mean`),
    /// where one exists.
    fn gaussian_moments(&self, _mean: &[f64], _cov: &DMatrix<f64>) -> Option<RewardMoments> {
        None
    }
}

/// `R(x) = c + bᵀ(x − x₀) + ½ (x − x₀)ᵀ H (x − x₀)` with symmetric `H`.
///
/// Its Gaussian moments are exact: `E = R(μ) + ½ tr(HΣ)`,
/// `Var = ∇R(μ)ᵀ Σ ∇R(μ) + ½ tr(HΣHΣ)`.
#[derive(Debug, Clone, PartialEq)]
pub struct QuadraticReward {
    c: f64,
    b: DVector<f64>,
    h: DMatrix<f64>,
    center: DVector<f64>,
}

impl QuadraticReward {
    /// `R(x) = c + bᵀx + ½ xᵀHx`; `H` is symmetrised.
    pub fn new(c: f64, b: Vec<f64>, h: DMatrix<f64>) -> Result<Self, DdpError> {
        let d = b.len();
        Self::centered(c, b, h, vec![0.0; d])
    }

    /// `R(x) = c + bᵀ(x − x₀) + ½ (x − x₀)ᵀ H (x − x₀)`; `H` is symmetrised.
    pub fn centered(
        c: f64,
        b: Vec<f64>,
        h: DMatrix<f64>,
        center: Vec<f64>,
    ) -> Result<Self, DdpError> {
        let d = b.len();
        if d == 0 {
            return Err(DdpError::Invalid {
                what: "quadratic reward",
                why: "dimension 0".into(),
            });
        }
        if h.nrows() != d || h.ncols() != d {
            return Err(DdpError::Dimension {
                what: "quadratic reward Hessian",
                expected: d,
                got: h.nrows().max(h.ncols()),
            });
        }
        if center.len() != d {
            return Err(DdpError::Dimension {
                what: "quadratic reward centre",
                expected: d,
                got: center.len(),
            });
        }
        let all_finite = c.is_finite()
            && b.iter().all(|v| v.is_finite())
            && h.iter().all(|v| v.is_finite())
            && center.iter().all(|v| v.is_finite());
        if !all_finite {
            return Err(DdpError::Invalid {
                what: "quadratic reward",
                why: "non-finite coefficient".into(),
            });
        }
        let h = (&h + h.transpose()) * 0.5;
        Ok(Self {
            c,
            b: DVector::from_vec(b),
            h,
            center: DVector::from_vec(center),
        })
    }

    /// `R(x) = −Σ_i w_i (x_i − t_i)²` (a weighted squared distance to a target).
    pub fn target(target: Vec<f64>, weights: Vec<f64>) -> Result<Self, DdpError> {
        if weights.len() != target.len() {
            return Err(DdpError::Dimension {
                what: "quadratic reward weights",
                expected: target.len(),
                got: weights.len(),
            });
        }
        let d = target.len();
        let h =
            DMatrix::from_diagonal(&DVector::from_iterator(d, weights.iter().map(|w| -2.0 * w)));
        Self::centered(0.0, vec![0.0; d], h, target)
    }

    /// The Hessian `H`.
    pub fn h(&self) -> &DMatrix<f64> {
        &self.h
    }

    fn offset(&self, x: &[f64]) -> DVector<f64> {
        DVector::from_iterator(
            self.center.len(),
            x.iter().zip(self.center.iter()).map(|(a, c)| a - c),
        )
    }
}

impl Reward for QuadraticReward {
    fn dim(&self) -> usize {
        self.b.len()
    }

    fn value(&self, x: &[f64]) -> f64 {
        let z = self.offset(x);
        self.c + self.b.dot(&z) + 0.5 * z.dot(&(&self.h * &z))
    }

    fn gradient(&self, x: &[f64]) -> DVector<f64> {
        let z = self.offset(x);
        &self.b + &self.h * z
    }

    fn hessian(&self, _x: &[f64]) -> Option<DMatrix<f64>> {
        Some(self.h.clone())
    }

    fn gaussian_moments(&self, mean: &[f64], cov: &DMatrix<f64>) -> Option<RewardMoments> {
        Some(RewardMoments::of_quadratic(
            self.value(mean),
            self.gradient(mean),
            &self.h,
            cov,
        ))
    }
}

type ValueFn = dyn Fn(&[f64]) -> f64 + Send + Sync;
type GradFn = dyn Fn(&[f64]) -> DVector<f64> + Send + Sync;
type HessFn = dyn Fn(&[f64]) -> DMatrix<f64> + Send + Sync;

/// A reward from closures: value, gradient and optionally the Hessian.
pub struct FnReward {
    dim: usize,
    value: Box<ValueFn>,
    gradient: Box<GradFn>,
    hessian: Option<Box<HessFn>>,
}

impl std::fmt::Debug for FnReward {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FnReward")
            .field("dim", &self.dim)
            .field("hessian", &self.hessian.is_some())
            .finish()
    }
}

impl FnReward {
    /// A reward on `dim`-dimensional states from its value and gradient.
    pub fn new(
        dim: usize,
        value: impl Fn(&[f64]) -> f64 + Send + Sync + 'static,
        gradient: impl Fn(&[f64]) -> DVector<f64> + Send + Sync + 'static,
    ) -> Self {
        Self {
            dim,
            value: Box::new(value),
            gradient: Box::new(gradient),
            hessian: None,
        }
    }

    /// Adds an analytic Hessian.
    pub fn with_hessian(
        mut self,
        hessian: impl Fn(&[f64]) -> DMatrix<f64> + Send + Sync + 'static,
    ) -> Self {
        self.hessian = Some(Box::new(hessian));
        self
    }
}

impl Reward for FnReward {
    fn dim(&self) -> usize {
        self.dim
    }

    fn value(&self, x: &[f64]) -> f64 {
        (self.value)(x)
    }

    fn gradient(&self, x: &[f64]) -> DVector<f64> {
        (self.gradient)(x)
    }

    fn hessian(&self, x: &[f64]) -> Option<DMatrix<f64>> {
        self.hessian.as_ref().map(|h| h(x))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn quadratic_value_gradient_and_moments() {
        let r = QuadraticReward::target(vec![0.5, 0.0], vec![100.0, 1.0]).unwrap();
        assert_eq!(r.value(&[0.5, 0.0]), 0.0);
        assert!((r.value(&[0.4, 0.2]) - (-100.0 * 0.01 - 0.04)).abs() < 1e-12);
        let g = r.gradient(&[0.4, 0.2]);
        assert!((g[0] - 20.0).abs() < 1e-12 && (g[1] + 0.4).abs() < 1e-12);
        // E = R(μ) + ½ tr(HΣ) = R(μ) − Σ w_i Σ_ii; Var = gᵀΣg + ½ tr(HΣHΣ).
        let cov = DMatrix::from_diagonal(&DVector::from_vec(vec![0.01, 0.04]));
        let m = r.gaussian_moments(&[0.4, 0.2], &cov).unwrap();
        assert!((m.mean - (-1.04 - 100.0 * 0.01 - 0.04)).abs() < 1e-12);
        let var = 400.0 * 0.01 + 0.16 * 0.04 + 0.5 * (200.0f64.powi(2) * 1e-4 + 4.0 * 0.0016);
        assert!((m.var - var).abs() < 1e-12);
        // General form with a non-symmetric H (symmetrised).
        let q = QuadraticReward::new(
            1.0,
            vec![1.0, 0.0],
            DMatrix::from_row_slice(2, 2, &[-2.0, 1.0, 0.0, -2.0]),
        )
        .unwrap();
        assert_eq!(q.h()[(0, 1)], 0.5);
        assert!((q.value(&[1.0, 1.0]) - (1.0 + 1.0 + 0.5 * (-2.0 + 1.0 - 2.0))).abs() < 1e-12);
        assert!(QuadraticReward::target(vec![0.0], vec![1.0, 2.0]).is_err());
        assert!(QuadraticReward::new(0.0, vec![1.0], DMatrix::zeros(2, 2)).is_err());
        assert!(QuadraticReward::new(f64::NAN, vec![1.0], DMatrix::zeros(1, 1)).is_err());
    }
}
