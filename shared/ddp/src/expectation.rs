//! Expected reward of a Gaussian state (ARCHITECTURE.md, “Expected reward”): the second-order approximation
//! `E[R] ≈ R(μ) + ½ tr(HΣ)`, `Var[R] ≈ ∇Rᵀ Σ ∇R + ½ tr(HΣHΣ)`, the unscented
//! transform, and closed forms supplied by the reward (exact for quadratics).
//!
//! Every method also returns the gradients of the mean and variance with respect to the
//! state mean μ (at fixed Σ) and to the covariance Σ (at fixed μ), which is what the
//! backward pass of the planner needs.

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
/// respect to the state mean (covariance held fixed) and to the state covariance (mean
/// held fixed; symmetric, each entry of Σ its own variable).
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
    /// `∂E[R]/∂Σ`.
    pub cov_grad_mean: DMatrix<f64>,
    /// `∂Var[R]/∂Σ`.
    pub cov_grad_var: DMatrix<f64>,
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

    /// `∂ std R / ∂Σ` (zero where the spread vanishes).
    pub fn cov_grad_std(&self) -> DMatrix<f64> {
        let s = self.std();
        if s > 1e-12 {
            &self.cov_grad_var / (2.0 * s)
        } else {
            DMatrix::zeros(self.cov_grad_var.nrows(), self.cov_grad_var.ncols())
        }
    }

    /// The exact moments of a quadratic with gradient `g` and Hessian `h` at the mean and
    /// value `r` there: `E = r + ½ tr(HΣ)`, `Var = gᵀΣg + ½ tr(HΣHΣ)`, with
    /// `∂E/∂Σ = ½H` and `∂Var/∂Σ = ggᵀ + HΣH`. The `∂/∂μ` parts are those of a quadratic
    /// (`g` and `2HΣg`); a caller whose `H` varies with μ adds the rest.
    pub fn of_quadratic(r: f64, g: DVector<f64>, h: &DMatrix<f64>, cov: &DMatrix<f64>) -> Self {
        let hs = h * cov;
        let sg = cov * &g;
        let var = g.dot(&sg) + 0.5 * (&hs * &hs).trace();
        let cov_grad_var = &g * g.transpose() + &hs * h;
        Self {
            mean: r + 0.5 * hs.trace(),
            var: var.max(0.0),
            grad_var: h * sg * 2.0,
            grad_mean: g,
            cov_grad_mean: h * 0.5,
            cov_grad_var,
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
    moments(reward, mean, cov, method, true)
}

/// [`reward_moments`]; with `cov_grads` false the Σ-gradients that cost extra reward
/// evaluations (the unscented transform's differences, the Hessian at Σ = 0) are left
/// zero: for forward-only evaluations, which use no gradient.
pub(crate) fn moments(
    reward: &dyn Reward,
    mean: &[f64],
    cov: &DMatrix<f64>,
    method: ExpectationMethod,
    cov_grads: bool,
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
        // At Σ = 0 every method reduces to the point value; the Σ-derivatives are those
        // of the second-order expansion, which every method matches to first order.
        let g = reward.gradient(mean);
        RewardMoments {
            mean: reward.value(mean),
            var: 0.0,
            cov_grad_mean: if cov_grads {
                hessian_of(reward, mean) * 0.5
            } else {
                DMatrix::zeros(d, d)
            },
            cov_grad_var: &g * g.transpose(),
            grad_mean: g,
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
            ExpectationMethod::Unscented { alpha, beta, kappa } if cov_grads => {
                with_cov_differences(cov, |c| {
                    unscented_transform(reward, mean, c, (alpha, beta, kappa))
                })?
            }
            ExpectationMethod::Unscented { alpha, beta, kappa } => {
                let (mean, var, grad_mean, grad_var) =
                    unscented_transform(reward, mean, cov, (alpha, beta, kappa))?;
                RewardMoments {
                    mean,
                    var,
                    grad_mean,
                    grad_var,
                    cov_grad_mean: DMatrix::zeros(d, d),
                    cov_grad_var: DMatrix::zeros(d, d),
                }
            }
        }
    };
    let finite = m.mean.is_finite()
        && m.var.is_finite()
        && m.grad_mean.iter().all(|v| v.is_finite())
        && m.grad_var.iter().all(|v| v.is_finite())
        && m.cov_grad_mean.iter().all(|v| v.is_finite())
        && m.cov_grad_var.iter().all(|v| v.is_finite());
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

/// Second-order moments. The μ-gradients include the third-derivative terms
/// `½ ∂tr(H(μ)Σ)/∂μ` and `½ ∂tr(HΣHΣ)/∂μ` by central differences of the Hessian, so
/// they are the gradients of exactly the values returned (the Σ-gradients are exact).
pub fn second_order(reward: &dyn Reward, mean: &[f64], cov: &DMatrix<f64>) -> RewardMoments {
    let d = mean.len();
    let h = hessian_of(reward, mean);
    let mut m = RewardMoments::of_quadratic(reward.value(mean), reward.gradient(mean), &h, cov);
    let mut xp = mean.to_vec();
    for j in 0..d {
        let step = 1e-4 * mean[j].abs().max(1.0);
        xp[j] = mean[j] + step;
        let (ep, vp) = curvature_terms(reward, &xp, cov);
        xp[j] = mean[j] - step;
        let (em, vm) = curvature_terms(reward, &xp, cov);
        xp[j] = mean[j];
        m.grad_mean[j] += (ep - em) / (2.0 * step);
        m.grad_var[j] += (vp - vm) / (2.0 * step);
    }
    m
}

/// The moments of `transform` (`E[R]`, `Var[R]` and their μ-gradients as a function of
/// Σ) with Σ-gradients by central differences (relative step 1e-4 of the largest
/// variance), so they cost `d(d+1)` more transforms.
fn with_cov_differences(
    cov: &DMatrix<f64>,
    transform: impl Fn(&DMatrix<f64>) -> Result<(f64, f64, DVector<f64>, DVector<f64>), DdpError>,
) -> Result<RewardMoments, DdpError> {
    let d = cov.nrows();
    let (e, var, grad_mean, grad_var) = transform(cov)?;
    let step = 1e-4 * cov.diagonal().amax().max(1e-12);
    let mut cov_grad_mean = DMatrix::zeros(d, d);
    let mut cov_grad_var = DMatrix::zeros(d, d);
    for i in 0..d {
        for j in i..d {
            // Σ ± step·(E_ij + E_ji)/2 moves f by ±step·G_ij for a symmetric G.
            let mut moved = [cov.clone(), cov.clone()];
            for (m, sign) in moved.iter_mut().zip([1.0, -1.0]) {
                let delta = if i == j {
                    sign * step
                } else {
                    sign * step * 0.5
                };
                m[(i, j)] += delta;
                if i != j {
                    m[(j, i)] += delta;
                }
            }
            let (ep, vp, _, _) = transform(&moved[0])?;
            let (em, vm, _, _) = transform(&moved[1])?;
            for (g, (p, m)) in [
                (&mut cov_grad_mean, (ep, em)),
                (&mut cov_grad_var, (vp, vm)),
            ] {
                g[(i, j)] = (p - m) / (2.0 * step);
                g[(j, i)] = g[(i, j)];
            }
        }
    }
    Ok(RewardMoments {
        mean: e,
        var,
        grad_mean,
        grad_var,
        cov_grad_mean,
        cov_grad_var,
    })
}

/// `E[R]`, `Var[R]` and their μ-gradients by the unscented transform with sigma points
/// `μ ± √(d+λ)·L_i`, `λ = α²(d+κ) − d`, `L Lᵀ = Σ` (symmetric square root, so singular Σ
/// is fine); `scaling` is (α, β, κ).
fn unscented_transform(
    reward: &dyn Reward,
    mean: &[f64],
    cov: &DMatrix<f64>,
    (alpha, beta, kappa): (f64, f64, f64),
) -> Result<(f64, f64, DVector<f64>, DVector<f64>), DdpError> {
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
    Ok((e, var, ge, gv))
}
