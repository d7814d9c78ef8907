//! Monte Carlo reference of a stochastic NN's predictive moments under an uncertain input:
//! the yardstick of the propagation modes (README, "Propagation modes").

use crate::{ModelError, StochasticNn};
use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// Moments of y = F(x) + ΔF(·)·η for x ~ N(μ, Σ), η ~ N(0, I) independent, raw units.
#[derive(Debug, Clone, PartialEq)]
pub struct McMoments {
    /// Input samples drawn.
    pub samples: usize,
    /// E[F(x)].
    pub mean: DVector<f64>,
    /// Cov[F(x)]: the mean net's part of the predictive covariance.
    pub cov_mean_net: DMatrix<f64>,
    /// E[ΔF(x)²] per output: the noise variance with the error net under the input
    /// distribution.
    pub err_sq: DVector<f64>,
    /// ΔF(μ)² per output: the paper's noise variance (exact).
    pub err_sq_at_mean: DVector<f64>,
}

impl McMoments {
    /// Cov[F(x) + ΔF(x)·η] = Cov[F(x)] + diag(E[ΔF(x)²]) (η has mean zero and is
    /// independent of x, so the two parts do not covary).
    pub fn cov_total(&self) -> DMatrix<f64> {
        &self.cov_mean_net + DMatrix::from_diagonal(&self.err_sq)
    }
}

/// A square root L of a symmetric positive semi-definite Σ (L·Lᵀ = Σ; negative
/// eigenvalues from rounding are taken as zero).
fn sqrt_psd(sigma: &DMatrix<f64>) -> Result<DMatrix<f64>, ModelError> {
    let sym = (sigma + sigma.transpose()) * 0.5;
    let eig = sym.symmetric_eigen();
    let scale = eig.eigenvalues.amax().max(f64::MIN_POSITIVE);
    if eig
        .eigenvalues
        .iter()
        .any(|&l| l < -1e-9 * scale || !l.is_finite())
    {
        return Err(ModelError::Invalid {
            what: "input covariance",
            why: "not positive semi-definite".into(),
        });
    }
    let root = eig.eigenvalues.map(|l| l.max(0.0).sqrt());
    Ok(&eig.eigenvectors * DMatrix::from_diagonal(&root))
}

/// Estimates [`McMoments`] from `samples` inputs x ~ N(μ, Σ) (raw units), in blocks of
/// 4096 through the deterministic nets. Sums are taken about F(μ) so that a tiny
/// spread around a large mean loses no digits.
pub fn monte_carlo(
    nn: &StochasticNn,
    mu: &[f64],
    sigma: &DMatrix<f64>,
    samples: usize,
    seed: u64,
) -> Result<McMoments, ModelError> {
    let d = mu.len();
    if sigma.shape() != (d, d) || samples < 2 {
        return Err(ModelError::Invalid {
            what: "Monte Carlo request",
            why: format!(
                "{d}-dim mean, {:?} covariance, {samples} samples",
                sigma.shape()
            ),
        });
    }
    let l = sqrt_psd(sigma)?;
    let mu_m = DMatrix::from_column_slice(d, 1, mu);
    let centre = nn.predict_mean_deterministic(&mu_m)?.column(0).into_owned();
    let at_mean = nn
        .predict_error_deterministic(&mu_m)?
        .column(0)
        .map(|e| e * e);
    let out = centre.len();
    let (mut s1, mut s2) = (DVector::zeros(out), DMatrix::zeros(out, out));
    let mut err_sq = DVector::zeros(out);
    let mut rng = StdRng::seed_from_u64(seed);
    let mut done = 0;
    while done < samples {
        let m = (samples - done).min(4096);
        let z = DMatrix::from_fn(d, m, |_, _| rng.sample::<f64, _>(StandardNormal));
        let mut x = &l * z;
        for mut c in x.column_iter_mut() {
            c += &mu_m.column(0);
        }
        let mut y = nn.predict_mean_deterministic(&x)?;
        for mut c in y.column_iter_mut() {
            c -= &centre;
        }
        s1 += y.column_sum();
        s2 += &y * y.transpose();
        err_sq += nn
            .predict_error_deterministic(&x)?
            .map(|e| e * e)
            .column_sum();
        done += m;
    }
    let n = samples as f64;
    let mean_shift = &s1 / n;
    let cov = (s2 - &mean_shift * mean_shift.transpose() * n) / (n - 1.0);
    Ok(McMoments {
        samples,
        mean: centre + mean_shift,
        cov_mean_net: cov,
        err_sq: err_sq / n,
        err_sq_at_mean: at_mean,
    })
}

/// ‖a − b‖_F / ‖b‖_F.
pub fn rel_frobenius(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    (a - b).norm() / b.norm().max(f64::MIN_POSITIVE)
}

/// ‖m − E_MC[F(x)]‖ in units of the Monte Carlo spread √tr Cov[F(x)].
pub fn mean_error_in_sd(m: &DVector<f64>, mc: &McMoments) -> f64 {
    (m - &mc.mean).norm() / mc.cov_mean_net.trace().max(f64::MIN_POSITIVE).sqrt()
}

/// A stochastic NN at (nearly) its random initialisation, to measure propagation on fresh
/// nets: the paper's initialisation, no standardisation, one training update on 20
/// inputs from N(0, I) (a model predicts only once trained). Returns the model and those
/// inputs (`in × 20`).
pub fn fresh_nn(
    in_dim: usize,
    out_dim: usize,
    hidden: &[usize],
    seed: u64,
) -> Result<(StochasticNn, DMatrix<f64>), ModelError> {
    let mut cfg = crate::NnConfig::paper(seed);
    cfg.hidden = hidden.to_vec();
    cfg.train_mean.max_updates = 1;
    cfg.train_err.max_updates = 1;
    let mut nn = StochasticNn::new(in_dim, out_dim, cfg)?;
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed);
    let x = DMatrix::from_fn(in_dim, 20, |_, _| rng.sample::<f64, _>(StandardNormal));
    let y = DMatrix::from_fn(out_dim, 20, |_, _| rng.sample::<f64, _>(StandardNormal));
    nn.add_samples(&x, &y)?;
    crate::OnlineModel::retrain(&mut nn)?;
    Ok((nn, x))
}

/// Per-coordinate standard deviation of data columns (`d × N`).
pub fn spread(data: &DMatrix<f64>) -> DVector<f64> {
    let n = data.ncols().max(1) as f64;
    DVector::from_fn(data.nrows(), |j, _| {
        let row = data.row(j);
        let m = row.sum() / n;
        (row.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt()
    })
}
