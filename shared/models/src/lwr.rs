//! Locally weighted regression, the paper's baseline (ARCHITECTURE.md, “Locally weighted regression”), behind the same
//! trait: Gaussian kernels with per-sample widths c_n = clip(0.7·nearest-neighbour
//! distance, c_min, c_max) widened by the input variance, weighted ridge regression with
//! a constant term, gradient = the local linear coefficients, and predictive covariance
//! = weighted residual covariance / (tr(W)(1 − D/N)) + Gᵀ Σ_x G.

use crate::io::{self, ModelKind};
use crate::nn::check_samples;
use crate::{
    BatchCov, GaussianBatch, ModelError, ModelTape, OnlineModel, PredictionBatch, StochasticModel,
    TrainReport,
};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU64, Ordering};

static NEXT_UID: AtomicU64 = AtomicU64::new(1);

fn new_uid() -> u64 {
    NEXT_UID.fetch_add(1, Ordering::Relaxed)
}

/// LWR settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LwrConfig {
    /// Kernel width = `c_gain` × distance to the nearest other sample (0.7) …
    pub c_gain: f64,
    /// … clipped below (0.01) …
    pub c_min: f64,
    /// … and above (1e6).
    pub c_max: f64,
    /// Ridge added to the weighted normal equations (1e-4).
    pub ridge: f64,
    /// Predictable from this many samples on (2).
    pub min_samples: usize,
}

impl Default for LwrConfig {
    fn default() -> Self {
        Self {
            c_gain: 0.7,
            c_min: 0.01,
            c_max: 1e6,
            ridge: 1e-4,
            min_samples: 2,
        }
    }
}

/// Locally weighted regression on all stored samples.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Lwr {
    config: LwrConfig,
    in_dim: usize,
    out_dim: usize,
    data_x: Vec<f64>,
    data_y: Vec<f64>,
    /// Kernel width per sample (valid for the first `fitted` samples).
    widths: Vec<f64>,
    fitted: usize,
    version: u64,
    #[serde(skip, default = "new_uid")]
    uid: u64,
}

/// Mean, covariance and local coefficients of one prediction.
type LocalFit = (Vec<f64>, DMatrix<f64>, DMatrix<f64>);

#[derive(Debug)]
struct LwrTape {
    uid: u64,
    version: u64,
    /// Per input, the local coefficients G (`in × out`).
    grads: Vec<DMatrix<f64>>,
}

impl Lwr {
    /// An empty model.
    pub fn new(in_dim: usize, out_dim: usize, config: LwrConfig) -> Result<Self, ModelError> {
        if in_dim == 0 || out_dim == 0 {
            return Err(ModelError::Invalid {
                what: "dimensions",
                why: format!("{in_dim} → {out_dim}"),
            });
        }
        Self::validate_config(&config)?;
        Ok(Self {
            config,
            in_dim,
            out_dim,
            data_x: Vec::new(),
            data_y: Vec::new(),
            widths: Vec::new(),
            fitted: 0,
            version: 0,
            uid: new_uid(),
        })
    }

    fn validate_config(c: &LwrConfig) -> Result<(), ModelError> {
        let ok = c.c_gain > 0.0
            && c.c_min > 0.0
            && c.c_max >= c.c_min
            && c.ridge >= 0.0
            && c.c_max.is_finite();
        if !ok {
            return Err(ModelError::Invalid {
                what: "LWR config",
                why: format!("{c:?}"),
            });
        }
        Ok(())
    }

    /// Adds samples (columns) without refitting.
    pub fn add_samples(&mut self, x: &DMatrix<f64>, y: &DMatrix<f64>) -> Result<(), ModelError> {
        check_samples(self.in_dim, self.out_dim, x, y)?;
        self.data_x.extend_from_slice(x.as_slice());
        self.data_y.extend_from_slice(y.as_slice());
        Ok(())
    }

    /// Kernel widths currently in use.
    pub fn widths(&self) -> &[f64] {
        &self.widths
    }

    fn sample(&self, i: usize) -> &[f64] {
        &self.data_x[i * self.in_dim..(i + 1) * self.in_dim]
    }

    /// Recomputes the kernel widths from the nearest-neighbour distances.
    fn refit(&mut self) {
        let n = self.num_samples();
        let c = &self.config;
        self.widths = (0..n)
            .map(|i| {
                let xi = self.sample(i);
                let mut best = f64::INFINITY;
                for j in (0..n).filter(|&j| j != i) {
                    let d2: f64 = xi
                        .iter()
                        .zip(self.sample(j))
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum();
                    best = best.min(d2);
                }
                let d = if best.is_finite() {
                    best.sqrt()
                } else {
                    c.c_max
                };
                (c.c_gain * d).clamp(c.c_min, c.c_max)
            })
            .collect();
        self.fitted = n;
        self.version += 1;
    }

    /// Prediction for one input: mean, covariance and local coefficients G (`in × out`).
    #[allow(clippy::needless_range_loop)]
    fn predict_one_impl(
        &self,
        mu: &[f64],
        sigma: Option<&DMatrix<f64>>,
    ) -> Result<LocalFit, ModelError> {
        let (d, o, n) = (self.in_dim, self.out_dim, self.fitted);
        let var_d: Vec<f64> = (0..d).map(|j| sigma.map_or(0.0, |s| s[(j, j)])).collect();
        // Log-weights, shifted so the largest weight is 1 (no underflow far from data;
        // weighted means and the covariance ratio are unchanged by the shift).
        let logw: Vec<f64> = (0..n)
            .map(|i| {
                let c2 = self.widths[i] * self.widths[i];
                -0.5 * self
                    .sample(i)
                    .iter()
                    .zip(mu)
                    .zip(&var_d)
                    .map(|((xn, x), v)| (x - xn) * (x - xn) / (c2 + v))
                    .sum::<f64>()
            })
            .collect();
        let lmax = logw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let w: Vec<f64> = logw.iter().map(|l| (l - lmax).exp()).collect();
        let p = d + 1;
        let mut a = DMatrix::<f64>::zeros(p, p);
        let mut b = DMatrix::<f64>::zeros(p, o);
        let mut phi = vec![0.0; p];
        for i in 0..n {
            phi[..d].copy_from_slice(self.sample(i));
            phi[d] = 1.0;
            let yi = &self.data_y[i * o..(i + 1) * o];
            for r in 0..p {
                let wr = w[i] * phi[r];
                for c in 0..=r {
                    a[(r, c)] += wr * phi[c];
                }
                for k in 0..o {
                    b[(r, k)] += wr * yi[k];
                }
            }
        }
        for r in 0..p {
            for c in 0..r {
                a[(c, r)] = a[(r, c)];
            }
            a[(r, r)] += self.config.ridge;
        }
        let chol = a.cholesky().ok_or_else(|| {
            ModelError::Numerical("LWR normal equations are not positive definite".into())
        })?;
        let beta = chol.solve(&b); // p × o
        let mut mean = vec![0.0; o];
        for k in 0..o {
            mean[k] = beta[(d, k)] + (0..d).map(|j| beta[(j, k)] * mu[j]).sum::<f64>();
        }
        // Weighted residual covariance.
        let mut rc = DMatrix::<f64>::zeros(o, o);
        let mut trw = 0.0;
        let mut r = vec![0.0; o];
        for i in 0..n {
            let xi = self.sample(i);
            let yi = &self.data_y[i * o..(i + 1) * o];
            for k in 0..o {
                r[k] = yi[k] - beta[(d, k)] - (0..d).map(|j| beta[(j, k)] * xi[j]).sum::<f64>();
            }
            for j in 0..o {
                for k in 0..o {
                    rc[(j, k)] += w[i] * r[j] * r[k];
                }
            }
            trw += w[i];
        }
        // (1 − D/N) ≤ 0 when N ≤ D: clipped to 1/N so the variance stays finite.
        let dof = (1.0 - d as f64 / n as f64).max(1.0 / n as f64);
        let mut cov = rc / (trw * dof);
        let g = beta.rows(0, d).into_owned(); // in × out
        if let Some(s) = sigma {
            cov += g.transpose() * s * &g;
        }
        if mean
            .iter()
            .chain(cov.iter())
            .chain(g.iter())
            .any(|x| !x.is_finite())
        {
            return Err(ModelError::Numerical("LWR prediction is not finite".into()));
        }
        Ok((mean, cov, g))
    }

    fn forward_impl(
        &self,
        inputs: &GaussianBatch,
    ) -> Result<(PredictionBatch, Vec<DMatrix<f64>>), ModelError> {
        if !self.is_predictable() {
            return Err(ModelError::NotTrained(format!(
                "LWR fitted on {} samples, needs {}",
                self.fitted, self.config.min_samples
            )));
        }
        inputs.check(self.in_dim)?;
        let n = inputs.len();
        let mut mean = DMatrix::zeros(self.out_dim, n);
        let mut covs = Vec::with_capacity(n);
        let mut grads = Vec::with_capacity(n);
        for i in 0..n {
            let mu: Vec<f64> = inputs.mean.column(i).iter().copied().collect();
            let sig = match &inputs.cov {
                BatchCov::Zero => None,
                BatchCov::Diagonal(v) => Some(DMatrix::from_diagonal(&v.column(i).into_owned())),
                BatchCov::Full(list) => Some(list[i].clone()),
            };
            let (m, c, g) = self.predict_one_impl(&mu, sig.as_ref())?;
            mean.column_mut(i).copy_from_slice(&m);
            covs.push(c);
            grads.push(g);
        }
        Ok((PredictionBatch { mean, cov: covs }, grads))
    }

    /// Serialises the model and its samples.
    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        io::encode(ModelKind::Lwr, self.in_dim, self.out_dim, self)
    }

    /// Decodes and validates a model written by [`to_bytes`](Self::to_bytes).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        let (h, mut m): (io::Header, Self) = io::decode(bytes, ModelKind::Lwr)?;
        let c = |s: String| ModelError::Corrupt(s);
        if (h.in_dim, h.out_dim) != (m.in_dim, m.out_dim) || m.in_dim == 0 || m.out_dim == 0 {
            return Err(h.dims_error(m.in_dim, m.out_dim));
        }
        Self::validate_config(&m.config).map_err(|e| c(e.to_string()))?;
        let n = m.data_x.len() / m.in_dim;
        if m.data_x.len() % m.in_dim != 0
            || m.data_y.len() != n * m.out_dim
            || m.fitted > n
            || m.widths.len() != m.fitted
        {
            return Err(c("LWR sample arrays have inconsistent lengths".into()));
        }
        m.uid = new_uid();
        Ok(m)
    }

    file_methods!();
}

impl StochasticModel for Lwr {
    fn input_dim(&self) -> usize {
        self.in_dim
    }

    fn output_dim(&self) -> usize {
        self.out_dim
    }

    fn is_predictable(&self) -> bool {
        self.fitted >= self.config.min_samples.max(1)
    }

    fn predict(&self, inputs: &GaussianBatch) -> Result<PredictionBatch, ModelError> {
        Ok(self.forward_impl(inputs)?.0)
    }

    fn predict_with_tape(
        &self,
        inputs: &GaussianBatch,
    ) -> Result<(PredictionBatch, ModelTape), ModelError> {
        let (p, grads) = self.forward_impl(inputs)?;
        Ok((
            p,
            ModelTape(Box::new(LwrTape {
                uid: self.uid,
                version: self.version,
                grads,
            })),
        ))
    }

    fn vjp_mean(
        &self,
        tape: &ModelTape,
        out_grad: &DMatrix<f64>,
    ) -> Result<DMatrix<f64>, ModelError> {
        let t = tape.downcast::<LwrTape>()?;
        if t.uid != self.uid || t.version != self.version {
            return Err(ModelError::ForeignTape);
        }
        if out_grad.nrows() != self.out_dim {
            return Err(ModelError::Dimension {
                what: "output gradient rows",
                expected: self.out_dim,
                got: out_grad.nrows(),
            });
        }
        if out_grad.ncols() != t.grads.len() {
            return Err(ModelError::Dimension {
                what: "output gradient columns",
                expected: t.grads.len(),
                got: out_grad.ncols(),
            });
        }
        let mut r = DMatrix::zeros(self.in_dim, t.grads.len());
        for (i, g) in t.grads.iter().enumerate() {
            r.column_mut(i).copy_from(&(g * out_grad.column(i)));
        }
        Ok(r)
    }
}

impl OnlineModel for Lwr {
    fn add_sample(&mut self, x: &[f64], y: &[f64]) -> Result<(), ModelError> {
        self.add_samples(
            &DMatrix::from_column_slice(x.len(), 1, x),
            &DMatrix::from_column_slice(y.len(), 1, y),
        )
    }

    fn retrain(&mut self) -> Result<TrainReport, ModelError> {
        self.refit();
        Ok(TrainReport {
            samples: self.fitted,
            trained: self.is_predictable(),
            ..TrainReport::default()
        })
    }

    fn num_samples(&self) -> usize {
        self.data_x.len() / self.in_dim
    }

    fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        Lwr::to_bytes(self)
    }
}
