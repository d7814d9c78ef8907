//! The global phase before the gradient ascent: a batched screen of a regular grid
//! over the whole action box, refined by a beam search, whose best distinct plans
//! become the starts.

use super::beam::{BeamSearch, Pool};
use super::config::DdpConfig;
use super::plan::PlanStats;
use super::starts::initial_points;
use super::unit::UnitBox;
use crate::chain::Actions;
use crate::error::DdpError;
use crate::eval::Evaluator;
use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;

/// The starting points of the gradient ascent in unit coordinates: the warm starts,
/// then the screen's best distinct plans (or uniform random points without a screen).
pub(super) fn starting_points(
    evaluator: &Evaluator<'_>,
    unit: &UnitBox,
    warm: &[Actions],
    cfg: &DdpConfig,
    rng: &mut StdRng,
    stats: &mut PlanStats,
) -> Result<Vec<DVector<f64>>, DdpError> {
    let to_units = |m: &DMatrix<f64>| -> Vec<DVector<f64>> {
        (0..m.ncols()).map(|j| unit.to_unit(m, j)).collect()
    };
    if cfg.screening <= cfg.random_starts {
        return Ok(to_units(&initial_points(
            evaluator,
            warm,
            cfg.random_starts,
            rng,
        )?));
    }
    let mut starts = if warm.is_empty() {
        Vec::new()
    } else {
        to_units(&initial_points(evaluator, warm, 0, rng)?)
    };
    if cfg.random_starts > 0 {
        let search = BeamSearch {
            grid: points_per_dim(cfg.screening, unit.dim()),
            width: cfg.refine.width,
            levels: cfg.refine.levels,
        };
        let pool = search.run(evaluator, unit, stats)?;
        let best = distinct_best(unit, &pool, cfg.random_starts, cfg.screening_distance);
        if best.is_empty() && starts.is_empty() {
            return Err(DdpError::Numerical(
                "no screened plan has a finite predicted value".into(),
            ));
        }
        starts.extend(best);
    }
    if starts.is_empty() {
        return Err(DdpError::Invalid {
            what: "starts",
            why: "no warm start and no random start".into(),
        });
    }
    Ok(starts)
}

/// The largest `m ≥ 2` with `m^p ≤ plans` (2 when even that is too many).
fn points_per_dim(plans: usize, p: usize) -> usize {
    let fits = |m: usize| {
        u32::try_from(p)
            .ok()
            .and_then(|e| m.checked_pow(e))
            .is_some_and(|t| t <= plans)
    };
    let mut m = 2;
    while fits(m + 1) {
        m += 1;
    }
    m
}

/// Up to `k` plans of the pool in order of value, skipping any closer than `distance`
/// (∞-norm over the free parameters, unit coordinates) to one already chosen so that
/// the starts cover several basins, filled up with the best skipped ones.
fn distinct_best(unit: &UnitBox, pool: &Pool, k: usize, distance: f64) -> Vec<DVector<f64>> {
    let width = unit.width();
    let apart = |a: &DVector<f64>, b: &DVector<f64>| {
        (0..a.len())
            .filter(|&i| width[i] > 0.0)
            .map(|i| (a[i] - b[i]).abs())
            .fold(0.0, f64::max)
            >= distance
    };
    let mut chosen: Vec<DVector<f64>> = Vec::with_capacity(k);
    let mut skipped = Vec::new();
    for c in pool.ranked() {
        if chosen.len() == k {
            break;
        }
        let u = pool.point(c);
        if chosen.iter().all(|o| apart(o, &u)) {
            chosen.push(u);
        } else if skipped.len() < k {
            skipped.push(u);
        }
    }
    let missing = k - chosen.len();
    chosen.extend(skipped.into_iter().take(missing));
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn screen_grid_size() {
        assert_eq!(points_per_dim(4096, 3), 16);
        assert_eq!(points_per_dim(4095, 3), 15);
        assert_eq!(points_per_dim(4096, 2), 64);
        assert_eq!(points_per_dim(100, 1), 100);
        assert_eq!(points_per_dim(3, 8), 2);
    }
}
