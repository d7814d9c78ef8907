//! The optional linear part of the NN's mean model: `y ≈ A x + b` fit by ridge regression
//! on the standardised samples (the intercept is not penalised). Many sub-process maps are
//! close to linear in places (a commanded point and where the lip ends up, a position
//! passed through); with a few dozen samples a small ReLU net learns such a map to a few
//! per cent of its range, a line to the noise.

use crate::{BatchCov, ModelError};
use nalgebra::DMatrix;

/// Least-squares `[A b]` (`out × (in + 1)`) minimising ‖A x + b − y‖² + ridge·‖A‖².
pub fn fit(x: &DMatrix<f64>, y: &DMatrix<f64>, ridge: f64) -> Result<DMatrix<f64>, ModelError> {
    let (d, n) = x.shape();
    let mut xt = DMatrix::from_element(d + 1, n, 1.0);
    xt.rows_mut(0, d).copy_from(x);
    let mut gram = &xt * xt.transpose();
    for i in 0..d {
        gram[(i, i)] += ridge;
    }
    // A tiny jitter keeps the system solvable when a coordinate never varies and the
    // ridge is 0.
    for i in 0..=d {
        gram[(i, i)] += 1e-12 * n.max(1) as f64;
    }
    let rhs = &xt * y.transpose();
    let chol = gram.cholesky().ok_or_else(|| {
        ModelError::Numerical("the linear part's normal equations are singular".into())
    })?;
    let w = chol.solve(&rhs).transpose();
    if w.iter().any(|v| !v.is_finite()) {
        return Err(ModelError::Numerical(
            "the linear part is not finite".into(),
        ));
    }
    Ok(w)
}

/// What the nets train on: with a ridge penalty, the line fit to `(x, y)` and what it
/// leaves of `y`; without, `y` itself.
pub fn split(
    x: &DMatrix<f64>,
    y: DMatrix<f64>,
    ridge: Option<f64>,
) -> Result<(DMatrix<f64>, Option<DMatrix<f64>>), ModelError> {
    match ridge {
        Some(l) => {
            let w = fit(x, &y, l)?;
            Ok((y - apply(&w, x), Some(w)))
        }
        None => Ok((y, None)),
    }
}

/// `A` of `[A b]`.
pub fn a(w: &DMatrix<f64>) -> DMatrix<f64> {
    w.columns(0, w.ncols() - 1).into_owned()
}

/// `A x + b` for every column of `x`.
pub fn apply(w: &DMatrix<f64>, x: &DMatrix<f64>) -> DMatrix<f64> {
    let d = w.ncols() - 1;
    let mut y = w.columns(0, d) * x;
    for mut col in y.column_iter_mut() {
        col += w.column(d);
    }
    y
}

/// Adds `A Σᵢ Aᵀ` to each output covariance.
pub fn add_covariance(w: &DMatrix<f64>, cov: &BatchCov, covs: &mut [DMatrix<f64>]) {
    let a = a(w);
    match cov {
        BatchCov::Zero => {}
        BatchCov::Diagonal(v) => {
            for (i, c) in covs.iter_mut().enumerate() {
                let mut av = a.clone();
                for (k, mut col) in av.column_iter_mut().enumerate() {
                    col *= v[(k, i)];
                }
                *c += av * a.transpose();
            }
        }
        BatchCov::Full(list) => {
            for (c, s) in covs.iter_mut().zip(list) {
                *c += &a * s * a.transpose();
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_linear_map_and_adds_its_covariance() {
        let x = DMatrix::from_fn(2, 7, |r, c| (c as f64 * 0.7 + r as f64 * 1.3).sin());
        let truth = DMatrix::from_row_slice(2, 3, &[1.5, -2.0, 0.25, 0.0, 0.5, -1.0]);
        let y = apply(&truth, &x);
        let w = fit(&x, &y, 0.0).unwrap();
        assert!((&w - &truth).amax() < 1e-8, "{w}");
        // The ridge shrinks A, not b.
        let shrunk = fit(&x, &y, 100.0).unwrap();
        assert!(a(&shrunk).norm() < 0.5 * a(&truth).norm());
        let s = DMatrix::from_row_slice(2, 2, &[0.3, 0.1, 0.1, 0.2]);
        let mut full = vec![DMatrix::zeros(2, 2)];
        add_covariance(&truth, &BatchCov::Full(vec![s.clone()]), &mut full);
        let want = a(&truth) * &s * a(&truth).transpose();
        assert!((&full[0] - &want).amax() < 1e-15);
        let mut diag = vec![DMatrix::zeros(2, 2)];
        let v = DMatrix::from_column_slice(2, 1, &[0.3, 0.2]);
        add_covariance(&truth, &BatchCov::Diagonal(v), &mut diag);
        let sd = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![0.3, 0.2]));
        let want = a(&truth) * sd * a(&truth).transpose();
        assert!((&diag[0] - &want).amax() < 1e-15);
    }
}
