//! Expected reward of a Gaussian state (ARCHITECTURE.md, “Expected reward”): the second-order approximation
//! `E[R] ≈ R(μ) + ½ tr(HΣ)`, `Var[R] ≈ ∇Rᵀ Σ ∇R + ½ tr(HΣHΣ)`, the unscented
//! transform, and closed forms supplied by the reward (exact for quadratics).
//!
//! Every method also returns the gradients of the mean and variance with respect to the
//! state mean μ at fixed Σ, which is what the backward pass of the planner needs.

use crate::error::DdpError;
use crate::reward::Reward;
use nalgebra::{DMatrix, DVector, SymmetricEigen};

/// How `E[R(x)]` and `Var[R(x)]` are computed for `x ~ N(μ, Σ)`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum ExpectationMethod {
    /// The reward's closed form where it has one, otherwise second order.
    #[default]
    Auto,
    /// Second-order Taylor expansion with the correct ½ factor.
    SecondOrder,
    /// Unscented transform with 2d+1 sigma points (scaling α, β, κ).
    Unscented {
        /// Spread of the sigma points around the mean: λ = α²(d + κ) − d.
        alpha: f64,
        /// Prior knowledge of the distribution, added to the centre point's covariance
        /// weight (2 is optimal for Gaussians).
        beta: f64,
        /// Secondary scaling in λ = α²(d + κ) − d.
        kappa: f64,
    },
    /// The reward's closed form; an error if it has none.
    ClosedForm,
}

impl ExpectationMethod {
    /// The unscented transform with α = 1, β = 2 (optimal for Gaussians), κ = 0.
    pub fn unscented() -> Self {
        Self::Unscented {
            alpha: 1.0,
            beta: 2.0,
            kappa: 0.0,
        }
    }
}

/// Mean and variance of a reward under a Gaussian state and their gradients with
/// respect to the state mean (covariance held fixed).
#[derive(Debug, Clone, PartialEq)]
pub struct RewardMoments {
    /// `E[R]`.
    pub mean: f64,
    /// `Var[R]` (≥ 0).
    pub var: f64,
    /// `∂E[R]/∂μ`.
    pub grad_mean: DVector<f64>,
    /// `∂Var[R]/∂μ`.
    pub grad_var: DVector<f64>,
}

impl RewardMoments {
    /// Standard deviation `√Var[R]`.
    pub fn std(&self) -> f64 {
        self.var.max(0.0).sqrt()
    }

    /// `∂ std R / ∂μ` (zero where the spread vanishes).
    pub fn grad_std(&self) -> DVector<f64> {
        let s = self.std();
        if s > 1e-12 {
            &self.grad_var / (2.0 * s)
        } else {
            DVector::zeros(self.grad_var.len())
        }
    }
}

/// Moments of `reward` for `x ~ N(mean, cov)` by `method`.
pub fn reward_moments(
    reward: &dyn Reward,
    mean: &[f64],
    cov: &DMatrix<f64>,
    method: ExpectationMethod,
) -> Result<RewardMoments, DdpError> {
    let d = reward.dim();
    if mean.len() != d {
        return Err(DdpError::Dimension {
            what: "reward state",
            expected: d,
            got: mean.len(),
        });
    }
    if cov.nrows() != d || cov.ncols() != d {
        return Err(DdpError::Dimension {
            what: "reward state covariance",
            expected: d,
            got: cov.nrows(),
        });
    }
    if !mean.iter().all(|v| v.is_finite()) || !cov.iter().all(|v| v.is_finite()) {
        return Err(DdpError::Numerical("non-finite state distribution".into()));
    }
    let m = if cov.iter().all(|v| *v == 0.0) {
        RewardMoments {
            mean: reward.value(mean),
            var: 0.0,
            grad_mean: reward.gradient(mean),
            grad_var: DVector::zeros(d),
        }
    } else {
        match method {
            ExpectationMethod::Auto => match reward.gaussian_moments(mean, cov) {
                Some(m) => m,
                None => second_order(reward, mean, cov),
            },
            ExpectationMethod::ClosedForm => {
                reward
                    .gaussian_moments(mean, cov)
                    .ok_or_else(|| DdpError::Invalid {
                        what: "expectation method",
                        why: "the reward has no closed-form expectation".into(),
                    })?
            }
            ExpectationMethod::SecondOrder => second_order(reward, mean, cov),
            ExpectationMethod::Unscented { alpha, beta, kappa } => {
                unscented(reward, mean, cov, alpha, beta, kappa)?
            }
        }
    };
    let finite = m.mean.is_finite()
        && m.var.is_finite()
        && m.grad_mean.iter().all(|v| v.is_finite())
        && m.grad_var.iter().all(|v| v.is_finite());
    if !finite {
        return Err(DdpError::Numerical("non-finite expected reward".into()));
    }
    Ok(m)
}

/// `∇²R(x)`: the reward's own Hessian, or central differences of its gradient.
pub fn hessian_of(reward: &dyn Reward, x: &[f64]) -> DMatrix<f64> {
    if let Some(h) = reward.hessian(x) {
        return h;
    }
    let d = x.len();
    let mut h = DMatrix::zeros(d, d);
    let mut xp = x.to_vec();
    for j in 0..d {
        let step = 1e-5 * x[j].abs().max(1.0);
        xp[j] = x[j] + step;
        let gp = reward.gradient(&xp);
        xp[j] = x[j] - step;
        let gm = reward.gradient(&xp);
        xp[j] = x[j];
        for i in 0..d {
            h[(i, j)] = (gp[i] - gm[i]) / (2.0 * step);
        }
    }
    (&h + h.transpose()) * 0.5
}

/// `(½ tr(HΣ), ½ tr(HΣHΣ))` for the Hessian at `x`.
fn curvature_terms(reward: &dyn Reward, x: &[f64], cov: &DMatrix<f64>) -> (f64, f64) {
    let hs = hessian_of(reward, x) * cov;
    (0.5 * hs.trace(), 0.5 * (&hs * &hs).trace())
}

/// Second-order moments. The gradients include the third-derivative terms
/// `½ ∂tr(H(μ)Σ)/∂μ` and `½ ∂tr(HΣHΣ)/∂μ` by central differences of the Hessian, so
/// they are the gradients of exactly the values returned.
pub fn second_order(reward: &dyn Reward, mean: &[f64], cov: &DMatrix<f64>) -> RewardMoments {
    let d = mean.len();
    let g = reward.gradient(mean);
    let h = hessian_of(reward, mean);
    let hs = &h * cov;
    let sg = cov * &g;
    let e = reward.value(mean) + 0.5 * hs.trace();
    let var = g.dot(&sg) + 0.5 * (&hs * &hs).trace();
    let mut grad_mean = g.clone();
    let mut grad_var = &h * sg * 2.0;
    let mut xp = mean.to_vec();
    for j in 0..d {
        let step = 1e-4 * mean[j].abs().max(1.0);
        xp[j] = mean[j] + step;
        let (ep, vp) = curvature_terms(reward, &xp, cov);
        xp[j] = mean[j] - step;
        let (em, vm) = curvature_terms(reward, &xp, cov);
        xp[j] = mean[j];
        grad_mean[j] += (ep - em) / (2.0 * step);
        grad_var[j] += (vp - vm) / (2.0 * step);
    }
    RewardMoments {
        mean: e,
        var: var.max(0.0),
        grad_mean,
        grad_var,
    }
}

/// Unscented-transform moments with sigma points `μ ± √(d+λ)·L_i`, `λ = α²(d+κ) − d`,
/// `L Lᵀ = Σ` (symmetric square root, so singular Σ is fine).
pub fn unscented(
    reward: &dyn Reward,
    mean: &[f64],
    cov: &DMatrix<f64>,
    alpha: f64,
    beta: f64,
    kappa: f64,
) -> Result<RewardMoments, DdpError> {
    let d = mean.len();
    let df = d as f64;
    let lambda = alpha * alpha * (df + kappa) - df;
    let c = df + lambda;
    if c.is_nan() || c <= 0.0 || !c.is_finite() {
        return Err(DdpError::Invalid {
            what: "unscented transform",
            why: format!("d + λ = {c} must be positive"),
        });
    }
    let eig = SymmetricEigen::try_new(cov.clone(), 1e-14, 10_000)
        .ok_or_else(|| DdpError::Numerical("eigendecomposition of a covariance failed".into()))?;
    let scale = c.sqrt();
    let wm0 = lambda / c;
    let wc0 = wm0 + 1.0 - alpha * alpha + beta;
    let wi = 0.5 / c;
    let mu = DVector::from_column_slice(mean);
    let mut values = Vec::with_capacity(2 * d + 1);
    let mut grads = Vec::with_capacity(2 * d + 1);
    values.push(reward.value(mean));
    grads.push(reward.gradient(mean));
    for i in 0..d {
        let l = eig.eigenvectors.column(i) * (eig.eigenvalues[i].max(0.0).sqrt() * scale);
        for sign in [1.0, -1.0] {
            let p = &mu + &l * sign;
            values.push(reward.value(p.as_slice()));
            grads.push(reward.gradient(p.as_slice()));
        }
    }
    let wm = |k: usize| if k == 0 { wm0 } else { wi };
    let wc = |k: usize| if k == 0 { wc0 } else { wi };
    let e: f64 = values.iter().enumerate().map(|(k, v)| wm(k) * v).sum();
    let mut ge = DVector::zeros(d);
    for (k, g) in grads.iter().enumerate() {
        ge.axpy(wm(k), g, 1.0);
    }
    let mut var = 0.0;
    let mut gv = DVector::zeros(d);
    for (k, (v, g)) in values.iter().zip(&grads).enumerate() {
        let r = v - e;
        var += wc(k) * r * r;
        gv.axpy(2.0 * wc(k) * r, &(g - &ge), 1.0);
    }
    if var < 0.0 {
        var = 0.0;
        gv.fill(0.0);
    }
    Ok(RewardMoments {
        mean: e,
        var,
        grad_mean: ge,
        grad_var: gv,
    })
}
