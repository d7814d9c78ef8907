//! A stage whose output copies some of its input: [`CarriedModel`] puts a learned model
//! of the other components together with the copied ones, so the chain sees one model
//! of the whole next state. What a sub-process cannot change (an episode's context, a
//! position nothing touches) is passed on exactly, with its own uncertainty, instead of
//! being learned as an identity map.

use std::sync::Arc;
use tasklevel_models::{
    BatchCov, GaussianBatch, InputAdjoint, ModelError, ModelTape, OutputAdjoint, PredictionBatch,
    StochasticModel,
};

/// `y[learned] = F(x)`, `y[out] = x[in]` for every carried pair `(out, in)`. For
/// `x ~ N(μ, Σ)`: `E[y[out]] = μ[in]`, `Cov[y[out], y[out']] = Σ[in, in']`, and the
/// learned block is `F`'s prediction; a carried and a learned component are
/// uncorrelated (the planner passes only variances between stages).
#[derive(Clone)]
pub struct CarriedModel {
    inner: Arc<dyn StochasticModel>,
    out_dim: usize,
    learned: Vec<usize>,
    carried: Vec<(usize, usize)>,
}

impl std::fmt::Debug for CarriedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CarriedModel")
            .field("out_dim", &self.out_dim)
            .field("learned", &self.learned)
            .field("carried", &self.carried)
            .finish_non_exhaustive()
    }
}

struct CarriedTape {
    inner: ModelTape,
    n: usize,
}

impl CarriedModel {
    /// `inner` predicts the components `learned` of an output of `out_dim`; the others
    /// are the `carried` pairs (output index, input index). Every output index must be
    /// learned or carried exactly once, every input index below `inner`'s input dim.
    pub fn new(
        inner: Arc<dyn StochasticModel>,
        out_dim: usize,
        learned: Vec<usize>,
        carried: Vec<(usize, usize)>,
    ) -> Result<Self, ModelError> {
        let invalid = |why: String| ModelError::Invalid {
            what: "carried model",
            why,
        };
        if learned.len() != inner.output_dim() {
            return Err(ModelError::Dimension {
                what: "learned outputs of a carried model",
                expected: inner.output_dim(),
                got: learned.len(),
            });
        }
        let mut seen = vec![0u8; out_dim];
        for &j in learned.iter().chain(carried.iter().map(|(j, _)| j)) {
            match seen.get_mut(j) {
                Some(s) => *s += 1,
                None => return Err(invalid(format!("output {j} is beyond {out_dim}"))),
            }
        }
        if let Some(j) = seen.iter().position(|&s| s != 1) {
            return Err(invalid(format!(
                "output {j} is {} times learned or carried, not once",
                seen[j]
            )));
        }
        if let Some((_, i)) = carried.iter().find(|(_, i)| *i >= inner.input_dim()) {
            return Err(invalid(format!(
                "carried input {i} is beyond the model's {} inputs",
                inner.input_dim()
            )));
        }
        Ok(Self {
            inner,
            out_dim,
            learned,
            carried,
        })
    }

    /// The learned model inside.
    pub fn inner(&self) -> &Arc<dyn StochasticModel> {
        &self.inner
    }

    fn assemble(&self, inputs: &GaussianBatch, p: PredictionBatch) -> PredictionBatch {
        let n = inputs.len();
        let mut mean = nalgebra::DMatrix::zeros(self.out_dim, n);
        for (r, &j) in self.learned.iter().enumerate() {
            mean.row_mut(j).copy_from(&p.mean.row(r));
        }
        for &(j, i) in &self.carried {
            mean.row_mut(j).copy_from(&inputs.mean.row(i));
        }
        let cov = p
            .cov
            .into_iter()
            .enumerate()
            .map(|(col, c)| {
                let mut full = nalgebra::DMatrix::zeros(self.out_dim, self.out_dim);
                for (r, &j) in self.learned.iter().enumerate() {
                    for (s, &k) in self.learned.iter().enumerate() {
                        full[(j, k)] = c[(r, s)];
                    }
                }
                for &(j, i) in &self.carried {
                    for &(k, l) in &self.carried {
                        full[(j, k)] = input_cov(&inputs.cov, col, i, l);
                    }
                }
                full
            })
            .collect();
        PredictionBatch { mean, cov }
    }

    /// The rows `learned` of `m` (`out × n`).
    fn learned_rows(&self, m: &nalgebra::DMatrix<f64>) -> nalgebra::DMatrix<f64> {
        nalgebra::DMatrix::from_fn(self.learned.len(), m.ncols(), |r, c| {
            m[(self.learned[r], c)]
        })
    }

    fn check_adjoint(
        &self,
        what: &'static str,
        m: &nalgebra::DMatrix<f64>,
    ) -> Result<(), ModelError> {
        if m.nrows() != self.out_dim {
            return Err(ModelError::Dimension {
                what,
                expected: self.out_dim,
                got: m.nrows(),
            });
        }
        Ok(())
    }
}

/// Entry `(i, l)` of input `col`'s covariance.
fn input_cov(cov: &BatchCov, col: usize, i: usize, l: usize) -> f64 {
    match cov {
        BatchCov::Zero => 0.0,
        BatchCov::Diagonal(v) if i == l => v[(i, col)],
        BatchCov::Diagonal(_) => 0.0,
        BatchCov::Full(list) => list[col][(i, l)],
    }
}

impl StochasticModel for CarriedModel {
    fn input_dim(&self) -> usize {
        self.inner.input_dim()
    }

    fn output_dim(&self) -> usize {
        self.out_dim
    }

    fn is_predictable(&self) -> bool {
        self.inner.is_predictable()
    }

    fn predict(&self, inputs: &GaussianBatch) -> Result<PredictionBatch, ModelError> {
        let p = self.inner.predict(inputs)?;
        Ok(self.assemble(inputs, p))
    }

    fn predict_with_tape(
        &self,
        inputs: &GaussianBatch,
    ) -> Result<(PredictionBatch, ModelTape), ModelError> {
        let (p, tape) = self.inner.predict_with_tape(inputs)?;
        let tape = ModelTape(Box::new(CarriedTape {
            inner: tape,
            n: inputs.len(),
        }));
        Ok((self.assemble(inputs, p), tape))
    }

    fn vjp_mean(
        &self,
        tape: &ModelTape,
        out_grad: &nalgebra::DMatrix<f64>,
    ) -> Result<nalgebra::DMatrix<f64>, ModelError> {
        let t = tape.downcast::<CarriedTape>()?;
        self.check_adjoint("output gradient rows", out_grad)?;
        let mut g = self
            .inner
            .vjp_mean(&t.inner, &self.learned_rows(out_grad))?;
        for &(j, i) in &self.carried {
            let row = g.row(i) + out_grad.row(j);
            g.row_mut(i).copy_from(&row);
        }
        Ok(g)
    }

    fn vjp_moments(
        &self,
        tape: &ModelTape,
        output: OutputAdjoint<'_>,
    ) -> Result<InputAdjoint, ModelError> {
        let t = tape.downcast::<CarriedTape>()?;
        self.check_adjoint("output mean adjoint rows", output.mean)?;
        let mean = self.learned_rows(output.mean);
        let covs: Option<Vec<nalgebra::DMatrix<f64>>> = output.cov.map(|list| {
            list.iter()
                .map(|c| {
                    nalgebra::DMatrix::from_fn(self.learned.len(), self.learned.len(), |r, s| {
                        c[(self.learned[r], self.learned[s])]
                    })
                })
                .collect()
        });
        let inner_out = match &covs {
            Some(c) => OutputAdjoint::of_moments(&mean, c),
            None => OutputAdjoint::of_mean(&mean),
        };
        let mut adj = self.inner.vjp_moments(&t.inner, inner_out)?;
        for &(j, i) in &self.carried {
            let row = adj.mean.row(i) + output.mean.row(j);
            adj.mean.row_mut(i).copy_from(&row);
        }
        if let Some(list) = output.cov {
            if list.len() != t.n || adj.cov.len() != t.n {
                return Err(ModelError::Dimension {
                    what: "output covariance adjoints",
                    expected: t.n,
                    got: list.len(),
                });
            }
            for (a, c) in adj.cov.iter_mut().zip(list) {
                for &(j, i) in &self.carried {
                    for &(k, l) in &self.carried {
                        a[(i, l)] += c[(j, k)];
                    }
                }
            }
        }
        Ok(adj)
    }

    fn exact_moment_gradients(&self) -> bool {
        self.inner.exact_moment_gradients()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::LinearGaussianModel;
    use nalgebra::{DMatrix, DVector};

    /// A learned part `y = A x + b` of 2 outputs from 3 inputs, and outputs 0 and 3
    /// carrying inputs 2 and 0.
    fn model() -> CarriedModel {
        let a = DMatrix::from_row_slice(2, 3, &[1.0, -2.0, 0.5, 0.3, 0.0, 1.5]);
        let q = DMatrix::from_row_slice(2, 2, &[0.01, 0.002, 0.002, 0.02]);
        let inner = LinearGaussianModel::new(a, DVector::from_vec(vec![0.1, -0.2]), q).unwrap();
        CarriedModel::new(Arc::new(inner), 4, vec![1, 2], vec![(0, 2), (3, 0)]).unwrap()
    }

    /// The same map written out as one linear model (the oracle).
    fn oracle() -> LinearGaussianModel {
        let a = DMatrix::from_row_slice(
            4,
            3,
            &[0.0, 0.0, 1.0, 1.0, -2.0, 0.5, 0.3, 0.0, 1.5, 1.0, 0.0, 0.0],
        );
        let mut q = DMatrix::zeros(4, 4);
        q[(1, 1)] = 0.01;
        q[(1, 2)] = 0.002;
        q[(2, 1)] = 0.002;
        q[(2, 2)] = 0.02;
        LinearGaussianModel::new(a, DVector::from_vec(vec![0.0, 0.1, -0.2, 0.0]), q).unwrap()
    }

    fn inputs() -> GaussianBatch {
        GaussianBatch {
            mean: DMatrix::from_column_slice(3, 2, &[0.2, -0.1, 0.4, 1.0, 0.5, -0.3]),
            cov: BatchCov::Diagonal(DMatrix::from_column_slice(
                3,
                2,
                &[0.01, 0.04, 0.09, 0.005, 0.02, 0.03],
            )),
        }
    }

    #[test]
    fn the_composed_moments_and_their_derivatives_are_those_of_the_whole_map() {
        let (m, o) = (model(), oracle());
        let x = inputs();
        let (p, tape) = m.predict_with_tape(&x).unwrap();
        let q = o.predict(&x).unwrap();
        assert!((&p.mean - &q.mean).amax() < 1e-15);
        for (a, b) in p.cov.iter().zip(&q.cov) {
            // The linear oracle correlates carried and learned outputs through Σ; the
            // composition keeps only the blocks: compare those.
            for (j, k) in [(0, 0), (3, 3), (0, 3), (1, 1), (1, 2), (2, 2)] {
                assert!((a[(j, k)] - b[(j, k)]).abs() < 1e-15, "({j}, {k})");
            }
            assert_eq!(a[(0, 1)], 0.0);
        }
        // Mean VJP against the oracle's (exact, the map is linear).
        let g = DMatrix::from_column_slice(4, 2, &[1.0, 2.0, -1.0, 0.5, 0.3, 0.0, 2.0, -1.0]);
        let (_, otape) = o.predict_with_tape(&x).unwrap();
        let want = o.vjp_mean(&otape, &g).unwrap();
        assert!((m.vjp_mean(&tape, &g).unwrap() - want).amax() < 1e-14);
        // Moment VJP against finite differences of a scalar of both output moments.
        let cov_adj: Vec<DMatrix<f64>> = (0..2)
            .map(|c| DMatrix::from_fn(4, 4, |i, j| 0.1 * (i + 2 * j + c) as f64))
            .collect();
        let adj = m
            .vjp_moments(&tape, OutputAdjoint::of_moments(&g, &cov_adj))
            .unwrap();
        let f = |x: &GaussianBatch| -> f64 {
            let p = m.predict(x).unwrap();
            let mut s = p.mean.component_mul(&g).sum();
            for (c, a) in p.cov.iter().zip(&cov_adj) {
                s += c.component_mul(a).sum();
            }
            s
        };
        let h = 1e-6;
        for col in 0..2 {
            for i in 0..3 {
                let (mut xp, mut xm) = (x.clone(), x.clone());
                xp.mean[(i, col)] += h;
                xm.mean[(i, col)] -= h;
                let fd = (f(&xp) - f(&xm)) / (2.0 * h);
                assert!((fd - adj.mean[(i, col)]).abs() < 1e-6, "mean {i},{col}");
                let (mut xp, mut xm) = (x.clone(), x.clone());
                bump_var(&mut xp, i, col, h);
                bump_var(&mut xm, i, col, -h);
                let fd = (f(&xp) - f(&xm)) / (2.0 * h);
                assert!(
                    (fd - adj.cov[col][(i, i)]).abs() < 1e-6,
                    "variance {i},{col}: {fd} vs {}",
                    adj.cov[col][(i, i)]
                );
            }
        }
    }

    fn bump_var(x: &mut GaussianBatch, i: usize, col: usize, h: f64) {
        if let BatchCov::Diagonal(v) = &mut x.cov {
            v[(i, col)] += h;
        }
    }

    #[test]
    fn an_output_learned_and_carried_or_neither_is_refused() {
        let inner: Arc<dyn StochasticModel> = model().inner().clone();
        assert!(CarriedModel::new(inner.clone(), 4, vec![1, 2], vec![(0, 2)]).is_err());
        assert!(CarriedModel::new(inner.clone(), 4, vec![1, 2], vec![(0, 2), (2, 0)]).is_err());
        assert!(CarriedModel::new(inner.clone(), 4, vec![1, 2], vec![(0, 2), (3, 7)]).is_err());
        assert!(CarriedModel::new(inner.clone(), 4, vec![1], vec![(0, 2), (3, 0)]).is_err());
        assert!(CarriedModel::new(inner, 4, vec![1, 2], vec![(0, 2), (3, 0)]).is_ok());
    }
}
