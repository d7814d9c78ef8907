//! The screen's search: a regular grid over the action box, then a beam refinement that
//! evaluates the grid neighbours of the best plans seen so far at halving steps.

use super::plan::PlanStats;
use super::unit::UnitBox;
use crate::error::DdpError;
use crate::eval::Evaluator;
use nalgebra::DVector;
use std::collections::HashSet;

/// Plan columns per forward batch.
const BATCH: usize = 4096;

/// Up to this many parameters a point's neighbours are the full `3^P − 1` stencil
/// (diagonals included, which a ridge across the axes needs); beyond it only the `2P`
/// points along the axes, so that a level stays affordable.
const FULL_STENCIL_MAX_DIM: usize = 4;

/// The grid-and-beam search over the unit box of a plan's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct BeamSearch {
    /// Coarse grid points per parameter (≥ 2, limits included).
    pub(super) grid: usize,
    /// Plans whose neighbours are evaluated at each level.
    pub(super) width: usize,
    /// Levels; the step halves at each.
    pub(super) levels: usize,
}

/// Every plan the search evaluated: lattice points and values. Points live on the
/// finest lattice of the search (the coarse grid subdivided `levels` times) as integer
/// coordinates (unit coordinates times `scale`), so that no plan is evaluated twice.
#[derive(Debug, Clone, Default)]
pub(super) struct Pool {
    lattice: Vec<Vec<i64>>,
    pub(super) values: Vec<f64>,
    scale: i64,
}

impl Pool {
    /// Number of plans.
    pub(super) fn len(&self) -> usize {
        self.values.len()
    }

    /// Plan `i` in unit coordinates.
    pub(super) fn point(&self, i: usize) -> DVector<f64> {
        let k = &self.lattice[i];
        DVector::from_fn(k.len(), |d, _| k[d] as f64 / self.scale as f64)
    }

    /// Indices of the finite plans, best first.
    pub(super) fn ranked(&self) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.len())
            .filter(|&c| self.values[c].is_finite())
            .collect();
        order.sort_by(|a, b| self.values[*b].total_cmp(&self.values[*a]));
        order
    }

    /// Evaluates lattice points in forward batches and appends them.
    fn extend(
        &mut self,
        evaluator: &Evaluator<'_>,
        unit: &UnitBox,
        lattice: Vec<Vec<i64>>,
        stats: &mut PlanStats,
    ) -> Result<(), DdpError> {
        let first = self.len();
        self.lattice.extend(lattice);
        let us: Vec<DVector<f64>> = (first..self.lattice.len()).map(|i| self.point(i)).collect();
        let params = unit.to_params(&us.iter().collect::<Vec<_>>());
        self.values.extend(evaluator.values(&params, BATCH)?);
        stats.evaluations += us.len();
        stats.batches += us.len().div_ceil(BATCH);
        Ok(())
    }
}

impl BeamSearch {
    /// Runs the search from the grid.
    pub(super) fn run(
        &self,
        evaluator: &Evaluator<'_>,
        unit: &UnitBox,
        stats: &mut PlanStats,
    ) -> Result<Pool, DdpError> {
        let (p, g) = (unit.dim(), self.grid.max(2));
        let mut step = 1i64 << self.levels.min(40);
        let mut pool = Pool {
            scale: (g as i64 - 1) * step,
            ..Pool::default()
        };
        let mut seen = HashSet::new();
        let mut grid = Vec::with_capacity(g.pow(p as u32));
        for idx in 0..g.pow(p as u32) {
            let mut rest = idx;
            let k: Vec<i64> = (0..p)
                .map(|_| {
                    let d = rest % g;
                    rest /= g;
                    d as i64 * step
                })
                .collect();
            seen.insert(k.clone());
            grid.push(k);
        }
        pool.extend(evaluator, unit, grid, stats)?;
        for _ in 0..self.levels {
            step /= 2;
            let mut new = Vec::new();
            for c in pool.ranked().into_iter().take(self.width) {
                for k in neighbours(&pool.lattice[c], step, pool.scale) {
                    if seen.insert(k.clone()) {
                        new.push(k);
                    }
                }
            }
            pool.extend(evaluator, unit, new, stats)?;
        }
        Ok(pool)
    }
}

/// The lattice neighbours of `k` at `step` (clipped into `[0, scale]`).
fn neighbours(k: &[i64], step: i64, scale: i64) -> Vec<Vec<i64>> {
    let p = k.len();
    let mut out = Vec::new();
    if p <= FULL_STENCIL_MAX_DIM {
        for code in 0..3usize.pow(p as u32) {
            let mut c = code;
            let q: Vec<i64> = k
                .iter()
                .map(|&ki| {
                    let s = (c % 3) as i64 - 1;
                    c /= 3;
                    (ki + s * step).clamp(0, scale)
                })
                .collect();
            if q != k {
                out.push(q);
            }
        }
    } else {
        for i in 0..p {
            for s in [-step, step] {
                let mut q = k.to_vec();
                q[i] = (q[i] + s).clamp(0, scale);
                if q != k {
                    out.push(q);
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stencils_clip_and_skip_the_centre() {
        assert_eq!(neighbours(&[4, 4], 2, 8).len(), 8);
        let corner = neighbours(&[0, 8], 2, 8);
        // Clipped copies of the corner itself are dropped; others may repeat (the
        // search's `seen` set removes them).
        assert!(corner.iter().all(|q| q != &vec![0, 8]));
        assert!(corner.contains(&vec![2, 6]) && corner.contains(&vec![0, 6]));
        assert_eq!(neighbours(&[1, 1, 1, 1, 1], 1, 4).len(), 10);
    }
}
