//! Calibration of predicted output distributions: the fraction of observed outputs within
//! ±1σ and ±2σ of the predicted mean (σ from the predicted covariance's diagonal), per
//! output dimension and pooled over dimensions.

use crate::{ModelError, PredictionBatch};
use nalgebra::{DMatrix, DVector};

/// Counts of observations inside the ±1σ and ±2σ intervals of their predictions.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Coverage {
    within_1sd: Vec<usize>,
    within_2sd: Vec<usize>,
    count: usize,
}

impl Coverage {
    /// No observations yet, for outputs of dimension `dim`.
    pub fn new(dim: usize) -> Self {
        Self {
            within_1sd: vec![0; dim],
            within_2sd: vec![0; dim],
            count: 0,
        }
    }

    /// Output dimension.
    pub fn dim(&self) -> usize {
        self.within_1sd.len()
    }

    /// Observations counted.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Counts observation `y` against the prediction N(`mean`, `cov`) (only the
    /// diagonal of `cov` is used; a zero σ covers only an exact hit).
    pub fn add(
        &mut self,
        mean: &DVector<f64>,
        cov: &DMatrix<f64>,
        y: &[f64],
    ) -> Result<(), ModelError> {
        let d = self.dim();
        for (what, got) in [
            ("predicted mean", mean.len()),
            ("predicted covariance", cov.nrows().min(cov.ncols())),
            ("observation", y.len()),
        ] {
            if got != d {
                return Err(ModelError::Dimension {
                    what,
                    expected: d,
                    got,
                });
            }
        }
        let var: Vec<f64> = (0..d).map(|j| cov[(j, j)]).collect();
        if mean.iter().chain(&var).chain(y).any(|v| !v.is_finite()) {
            return Err(ModelError::Invalid {
                what: "prediction or observation",
                why: "non-finite value".into(),
            });
        }
        for j in 0..d {
            let sd = var[j].max(0.0).sqrt();
            let e = (y[j] - mean[j]).abs();
            self.within_1sd[j] += usize::from(e <= sd);
            self.within_2sd[j] += usize::from(e <= 2.0 * sd);
        }
        self.count += 1;
        Ok(())
    }

    /// Counts every column of `y` (`dim × n`) against the matching prediction.
    pub fn add_batch(
        &mut self,
        pred: &PredictionBatch,
        y: &DMatrix<f64>,
    ) -> Result<(), ModelError> {
        if pred.mean.ncols() != y.ncols() || pred.cov.len() != y.ncols() {
            return Err(ModelError::Dimension {
                what: "observations for the predictions",
                expected: pred.mean.ncols(),
                got: y.ncols(),
            });
        }
        for (i, cov) in pred.cov.iter().enumerate() {
            let obs: Vec<f64> = y.column(i).iter().copied().collect();
            self.add(&pred.mean.column(i).into_owned(), cov, &obs)?;
        }
        Ok(())
    }

    /// Fraction inside ±1σ per output dimension (NaN before any observation).
    pub fn within_1sd(&self) -> Vec<f64> {
        self.fractions(&self.within_1sd)
    }

    /// Fraction inside ±2σ per output dimension (NaN before any observation).
    pub fn within_2sd(&self) -> Vec<f64> {
        self.fractions(&self.within_2sd)
    }

    /// Fraction inside ±1σ over all dimensions (NaN before any observation).
    pub fn pooled_1sd(&self) -> f64 {
        self.pooled(&self.within_1sd)
    }

    /// Fraction inside ±2σ over all dimensions (NaN before any observation).
    pub fn pooled_2sd(&self) -> f64 {
        self.pooled(&self.within_2sd)
    }

    fn fractions(&self, hits: &[usize]) -> Vec<f64> {
        hits.iter().map(|&h| ratio(h, self.count)).collect()
    }

    fn pooled(&self, hits: &[usize]) -> f64 {
        ratio(hits.iter().sum(), self.count * self.dim())
    }
}

fn ratio(hits: usize, total: usize) -> f64 {
    if total == 0 {
        f64::NAN
    } else {
        hits as f64 / total as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn counts_each_dimension_against_its_own_sigma() {
        let mut c = Coverage::new(2);
        assert!(c.pooled_1sd().is_nan() && c.within_2sd()[0].is_nan());
        let mean = DVector::from_vec(vec![0.0, 10.0]);
        let cov = DMatrix::from_row_slice(2, 2, &[1.0, 5.0, 5.0, 4.0]); // σ = 1, 2
        c.add(&mean, &cov, &[0.5, 13.0]).expect("add"); // z = 0.5, 1.5
        c.add(&mean, &cov, &[-1.0, 15.0]).expect("add"); // z = 1 (edge counts), 2.5
        c.add(&mean, &cov, &[3.0, 10.0]).expect("add"); // z = 3, 0
        assert_eq!(c.count(), 3);
        assert_eq!(c.within_1sd(), vec![2.0 / 3.0, 1.0 / 3.0]);
        assert_eq!(c.within_2sd(), vec![2.0 / 3.0, 2.0 / 3.0]);
        assert_eq!(c.pooled_1sd(), 0.5);
        assert_eq!(c.pooled_2sd(), 4.0 / 6.0);
        // zero variance covers only the exact value
        let zero = DMatrix::zeros(2, 2);
        let mut z = Coverage::new(2);
        z.add(&mean, &zero, &[0.0, 10.1]).expect("add");
        assert_eq!(z.within_2sd(), vec![1.0, 0.0]);
    }

    #[test]
    fn a_calibrated_gaussian_covers_68_and_95_percent() {
        let mut rng = StdRng::seed_from_u64(3);
        let n = 20_000;
        let sd = [0.5, 3.0];
        let mean = DMatrix::from_fn(2, n, |j, i| (i as f64 * 0.01).sin() * (j + 1) as f64);
        let y = DMatrix::from_fn(2, n, |j, i| {
            let e: f64 = StandardNormal.sample(&mut rng);
            mean[(j, i)] + sd[j] * e
        });
        let cov = DMatrix::from_diagonal(&DVector::from_vec(vec![0.25, 9.0]));
        let pred = PredictionBatch {
            mean,
            cov: vec![cov; n],
        };
        let mut c = Coverage::new(2);
        c.add_batch(&pred, &y).expect("batch");
        for (f1, f2) in c.within_1sd().into_iter().zip(c.within_2sd()) {
            assert!((f1 - 0.6827).abs() < 0.01, "±1σ {f1}");
            assert!((f2 - 0.9545).abs() < 0.005, "±2σ {f2}");
        }
        // a prediction twice too confident covers much less
        let narrow = PredictionBatch {
            mean: pred.mean.clone(),
            cov: pred.cov.iter().map(|c| c / 4.0).collect(),
        };
        let mut n2 = Coverage::new(2);
        n2.add_batch(&narrow, &y).expect("batch");
        assert!(
            (n2.pooled_1sd() - 0.383).abs() < 0.01,
            "{}",
            n2.pooled_1sd()
        );
    }

    #[test]
    fn shape_and_value_errors_are_refused() {
        let mut c = Coverage::new(2);
        let m = DVector::zeros(2);
        let cov = DMatrix::identity(2, 2);
        assert!(c.add(&m, &cov, &[0.0]).is_err());
        assert!(c.add(&DVector::zeros(3), &cov, &[0.0, 0.0]).is_err());
        assert!(c.add(&m, &DMatrix::identity(1, 1), &[0.0, 0.0]).is_err());
        assert!(c.add(&m, &cov, &[f64::NAN, 0.0]).is_err());
        assert_eq!(c.count(), 0);
        let pred = PredictionBatch {
            mean: DMatrix::zeros(2, 2),
            cov: vec![cov; 2],
        };
        assert!(c.add_batch(&pred, &DMatrix::zeros(2, 3)).is_err());
    }
}
