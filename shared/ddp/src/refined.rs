//! The refined dense grid: a regular grid whose best local maxima are each refined by
//! nested finer grids, the oracle the planner is measured against on real models.

use crate::chain::Actions;
use crate::error::DdpError;
use crate::eval::Evaluator;
use crate::planner::{Plan, PlanStats, finish_plan};
use crate::search::{GridSearch, Search, no_warm_starts};
use nalgebra::{DMatrix, DVector};
use std::time::Instant;

/// A [`GridSearch`] whose `cells` best local maxima (plans no grid neighbour beats) are
/// refined: around each, a grid of `points_per_dim` points per parameter spanning ± one
/// coarse grid step, re-centred on its best point and shrunk by `(points_per_dim − 1)/2`
/// on each of `levels` levels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RefinedGrid {
    /// The coarse grid (default 41 points per parameter).
    pub grid: GridSearch,
    /// Local maxima of the coarse grid that are refined, best first. Default 16.
    pub cells: usize,
    /// Points per parameter of each refinement grid (odd keeps the centre). Default 9.
    pub points_per_dim: usize,
    /// Refinement levels. Default 3 (a step of 1/64 of the coarse one at the end).
    pub levels: usize,
}

impl Default for RefinedGrid {
    fn default() -> Self {
        Self {
            grid: GridSearch::new(41),
            cells: 16,
            points_per_dim: 9,
            levels: 3,
        }
    }
}

/// What the coarse grid of a [`RefinedGrid`] saw.
#[derive(Debug, Clone, PartialEq)]
pub struct GridSurvey {
    /// The best coarse grid value.
    pub grid_best: f64,
    /// Number of strict local maxima of the coarse grid (better than every neighbour).
    pub strict_maxima: usize,
}

impl Search for RefinedGrid {
    type Found = (Plan, GridSurvey);

    fn search(
        &self,
        evaluator: &Evaluator<'_>,
        warm_starts: &[Actions],
    ) -> Result<(Plan, GridSurvey), DdpError> {
        no_warm_starts("refined grid", warm_starts)?;
        let started = Instant::now();
        if self.points_per_dim < 2 {
            return Err(DdpError::Invalid {
                what: "refined grid",
                why: "refinement needs at least 2 points per parameter".into(),
            });
        }
        let p = evaluator.n_params();
        let values = self.grid.values(evaluator)?;
        let maxima = local_maxima(&self.grid, p, &values);
        let grid_best = maxima.first().map_or(f64::NEG_INFINITY, |m| m.1);
        if !grid_best.is_finite() {
            return Err(DdpError::Numerical(
                "no grid plan has a finite value".into(),
            ));
        }
        let survey = GridSurvey {
            grid_best,
            strict_maxima: maxima.iter().filter(|m| m.2).count(),
        };
        let mut centres: Vec<(DVector<f64>, f64)> = maxima
            .iter()
            .take(self.cells.max(1))
            .map(|&(i, v, _)| (self.grid.point(evaluator, i), v))
            .collect();
        let (lo, hi) = evaluator.param_bounds();
        let g = self.grid.points_per_dim.max(2);
        let mut half = (&hi - &lo) / (g - 1) as f64;
        let mut stats = PlanStats {
            starts: values.len(),
            evaluations: values.len(),
            batches: values.len().div_ceil(self.grid.batch_size),
            ..PlanStats::default()
        };
        for _ in 0..self.levels {
            let offsets = self.offsets(p, &half);
            let mut batch = DMatrix::zeros(p, centres.len() * offsets.len());
            for (k, (c, _)) in centres.iter().enumerate() {
                for (t, o) in offsets.iter().enumerate() {
                    let q = DVector::from_fn(p, |i, _| (c[i] + o[i]).clamp(lo[i], hi[i]));
                    batch.set_column(k * offsets.len() + t, &q);
                }
            }
            let value = evaluator.values(&batch, self.grid.batch_size)?;
            stats.evaluations += batch.ncols();
            stats.batches += batch.ncols().div_ceil(self.grid.batch_size);
            for (k, (c, v)) in centres.iter_mut().enumerate() {
                for t in 0..offsets.len() {
                    let j = k * offsets.len() + t;
                    if value[j] > *v {
                        *v = value[j];
                        *c = batch.column(j).into_owned();
                    }
                }
            }
            half /= ((self.points_per_dim - 1) as f64 / 2.0).max(1.0);
        }
        let best = centres
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.1.total_cmp(&b.1.1))
            .map(|(k, _)| k)
            .unwrap_or(0);
        stats.best_start = best;
        let plan = finish_plan(evaluator, &centres[best].0, stats, started)?;
        Ok((plan, survey))
    }
}

impl RefinedGrid {
    /// The offsets of one refinement grid spanning `± half` per parameter.
    fn offsets(&self, p: usize, half: &DVector<f64>) -> Vec<DVector<f64>> {
        let r = self.points_per_dim;
        let fine = GridSearch::new(r);
        let count = r.pow(p as u32);
        (0..count)
            .map(|idx| {
                let d = fine.digits(p, idx);
                DVector::from_fn(p, |i, _| {
                    half[i] * (2.0 * d[i] as f64 / (r - 1) as f64 - 1.0)
                })
            })
            .collect()
    }
}

/// The grid plans no neighbour (in the 3^P − 1 surrounding cells) beats, best first, as
/// (index, value, strict).
fn local_maxima(grid: &GridSearch, p: usize, values: &[f64]) -> Vec<(usize, f64, bool)> {
    let g = grid.points_per_dim.max(1);
    let mut out = Vec::new();
    for (idx, &v) in values.iter().enumerate() {
        if !v.is_finite() {
            continue;
        }
        let digits = grid.digits(p, idx);
        let mut is_max = true;
        let mut strict = true;
        for nb in neighbours(&digits, g) {
            let w = values[nb];
            if w > v {
                is_max = false;
                break;
            }
            if w == v {
                strict = false;
            }
        }
        if is_max {
            out.push((idx, v, strict));
        }
    }
    out.sort_by(|a, b| b.1.total_cmp(&a.1));
    out
}

/// Indices of the grid neighbours of the cell with these digits.
fn neighbours(digits: &[usize], g: usize) -> Vec<usize> {
    let p = digits.len();
    let mut out = Vec::with_capacity(3usize.pow(p as u32));
    for code in 0..3usize.pow(p as u32) {
        let mut c = code;
        let mut idx = 0;
        let mut stride = 1;
        let mut inside = true;
        let mut centre = true;
        for &d in digits {
            let step = c % 3;
            c /= 3;
            centre &= step == 1;
            match (d + step).checked_sub(1) {
                Some(n) if n < g => idx += n * stride,
                _ => inside = false,
            }
            stride *= g;
        }
        if inside && !centre {
            out.push(idx);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn neighbours_of_corner_and_centre() {
        assert_eq!(neighbours(&[0, 0], 3).len(), 3);
        let mut n = neighbours(&[1, 1], 3);
        n.sort();
        assert_eq!(n, vec![0, 1, 2, 3, 5, 6, 7, 8]);
        let g = GridSearch::new(3);
        // One peak at (1, 1): the only local maximum.
        let v = [1.0, 1.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 2.0];
        let m = local_maxima(&g, 2, &v);
        assert_eq!(m, vec![(4, 5.0, true)]);
        // A plateau of two (not strict) and a strict corner maximum.
        let v = [3.0, 3.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 2.0];
        let m = local_maxima(&g, 2, &v);
        assert_eq!(m, vec![(0, 3.0, false), (1, 3.0, false), (8, 2.0, true)]);
    }
}
