//! The screen before the gradient ascent: uniform candidates evaluated in one forward
//! batch, whose best distinct ones become the starts.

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
/// then the best distinct of `screening` uniform candidates (or `random_starts`
/// uniform points without a screen).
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
    let pool = initial_points(evaluator, &[], cfg.screening, rng)?;
    let eval = evaluator.evaluate(&pool)?;
    stats.evaluations += pool.ncols();
    stats.batches += 1;
    let candidates = to_units(&pool);
    let mut starts = if warm.is_empty() {
        Vec::new()
    } else {
        to_units(&initial_points(evaluator, warm, 0, rng)?)
    };
    starts.extend(distinct_best(
        unit,
        &candidates,
        &eval.value,
        cfg.random_starts,
        cfg.screening_distance,
    ));
    Ok(starts)
}

/// Up to `k` candidates in order of value, skipping any closer than `distance`
/// (∞-norm over the free parameters, unit coordinates) to one already chosen so that
/// the starts cover several basins, filled up with the best skipped ones.
fn distinct_best(
    unit: &UnitBox,
    points: &[DVector<f64>],
    values: &[f64],
    k: usize,
    distance: f64,
) -> Vec<DVector<f64>> {
    let width = unit.width();
    let apart = |a: &DVector<f64>, b: &DVector<f64>| {
        (0..a.len())
            .filter(|&i| width[i] > 0.0)
            .map(|i| (a[i] - b[i]).abs())
            .fold(0.0, f64::max)
            >= distance
    };
    let mut ranked: Vec<usize> = (0..points.len()).collect();
    ranked.sort_by(|a, b| values[*b].total_cmp(&values[*a]));
    let mut chosen: Vec<DVector<f64>> = Vec::with_capacity(k);
    let mut skipped = Vec::new();
    for c in ranked {
        if chosen.len() == k {
            break;
        }
        if chosen.iter().all(|o| apart(o, &points[c])) {
            chosen.push(points[c].clone());
        } else if skipped.len() < k {
            skipped.push(points[c].clone());
        }
    }
    let missing = k - chosen.len();
    chosen.extend(skipped.into_iter().take(missing));
    chosen
}
