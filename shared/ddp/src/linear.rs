//! A linear-Gaussian stage model `y = A x + b + ε`, `ε ~ N(0, Q)`: exact moment
//! propagation, used for analytic test chains and as a reference model.

use nalgebra::{DMatrix, DVector};
use tasklevel_models::{
    BatchCov, GaussianBatch, InputAdjoint, ModelError, ModelTape, OutputAdjoint, PredictionBatch,
    StochasticModel,
};

/// `y = A x + b + ε` with `ε ~ N(0, Q)`. For `x ~ N(μ, Σ)`: `E[y] = Aμ + b`,
/// `Cov[y] = AΣAᵀ + Q` (exact).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearGaussianModel {
    a: DMatrix<f64>,
    b: DVector<f64>,
    q: DMatrix<f64>,
}

struct LinearTape {
    n: usize,
}

impl LinearGaussianModel {
    /// A model from `A` (out × in), `b` (out) and the noise covariance `Q` (out × out,
    /// symmetric positive semi-definite; symmetrised here).
    pub fn new(a: DMatrix<f64>, b: DVector<f64>, q: DMatrix<f64>) -> Result<Self, ModelError> {
        if b.len() != a.nrows() {
            return Err(ModelError::Dimension {
                what: "linear model offset",
                expected: a.nrows(),
                got: b.len(),
            });
        }
        if q.nrows() != a.nrows() || q.ncols() != a.nrows() {
            return Err(ModelError::Dimension {
                what: "linear model noise",
                expected: a.nrows(),
                got: q.nrows(),
            });
        }
        let finite = a
            .iter()
            .chain(b.iter())
            .chain(q.iter())
            .all(|v| v.is_finite());
        if !finite {
            return Err(ModelError::Invalid {
                what: "linear model",
                why: "non-finite coefficient".into(),
            });
        }
        let q = (&q + q.transpose()) * 0.5;
        Ok(Self { a, b, q })
    }

    /// `A`.
    pub fn a(&self) -> &DMatrix<f64> {
        &self.a
    }

    /// `b`.
    pub fn b(&self) -> &DVector<f64> {
        &self.b
    }

    /// `Q`.
    pub fn q(&self) -> &DMatrix<f64> {
        &self.q
    }
}

impl StochasticModel for LinearGaussianModel {
    fn input_dim(&self) -> usize {
        self.a.ncols()
    }

    fn output_dim(&self) -> usize {
        self.a.nrows()
    }

    fn is_predictable(&self) -> bool {
        true
    }

    fn predict(&self, inputs: &GaussianBatch) -> Result<PredictionBatch, ModelError> {
        inputs.check(self.a.ncols())?;
        let n = inputs.len();
        let mut mean = &self.a * &inputs.mean;
        for mut c in mean.column_iter_mut() {
            c += &self.b;
        }
        let cov = match &inputs.cov {
            BatchCov::Zero => vec![self.q.clone(); n],
            BatchCov::Diagonal(v) => (0..n)
                .map(|i| {
                    let mut asd = self.a.clone();
                    for (j, mut col) in asd.column_iter_mut().enumerate() {
                        col *= v[(j, i)];
                    }
                    &asd * self.a.transpose() + &self.q
                })
                .collect(),
            BatchCov::Full(s) => s
                .iter()
                .map(|s| &self.a * s * self.a.transpose() + &self.q)
                .collect(),
        };
        Ok(PredictionBatch { mean, cov })
    }

    fn predict_with_tape(
        &self,
        inputs: &GaussianBatch,
    ) -> Result<(PredictionBatch, ModelTape), ModelError> {
        let p = self.predict(inputs)?;
        Ok((p, ModelTape(Box::new(LinearTape { n: inputs.len() }))))
    }

    fn vjp_mean(
        &self,
        tape: &ModelTape,
        out_grad: &DMatrix<f64>,
    ) -> Result<DMatrix<f64>, ModelError> {
        let t = tape.downcast::<LinearTape>()?;
        if out_grad.nrows() != self.a.nrows() || out_grad.ncols() != t.n {
            return Err(ModelError::Dimension {
                what: "linear model output gradient",
                expected: self.a.nrows(),
                got: out_grad.nrows(),
            });
        }
        Ok(self.a.transpose() * out_grad)
    }

    fn exact_moment_gradients(&self) -> bool {
        true
    }

    /// `∂f/∂μ = Aᵀ g` and `∂f/∂Σ = Aᵀ G A` (`Cov[y] = AΣAᵀ + Q`).
    fn vjp_moments(
        &self,
        tape: &ModelTape,
        output: OutputAdjoint<'_>,
    ) -> Result<InputAdjoint, ModelError> {
        let mean = self.vjp_mean(tape, output.mean)?;
        let d = self.a.ncols();
        let cov = match output.cov {
            None => vec![DMatrix::zeros(d, d); mean.ncols()],
            Some(list) => {
                if list.len() != mean.ncols()
                    || list
                        .iter()
                        .any(|g| g.shape() != (self.a.nrows(), self.a.nrows()))
                {
                    return Err(ModelError::Dimension {
                        what: "linear model covariance gradient",
                        expected: self.a.nrows(),
                        got: list.first().map_or(0, |g| g.nrows()),
                    });
                }
                list.iter()
                    .map(|g| {
                        let g = (g + g.transpose()) * 0.5;
                        self.a.transpose() * g * &self.a
                    })
                    .collect()
            }
        };
        Ok(InputAdjoint { mean, cov })
    }
}
