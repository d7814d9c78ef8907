//! The local phase: multi-start projected gradient ascent in unit coordinates, each
//! iteration one batched forward pass with tape and backward pass over every active
//! start's trial (plus, for models without exact moment gradients, a forward batch of
//! finite-difference neighbours).

use super::config::{DdpConfig, StepRule};
use super::fd::{fd_gradient, fd_points, finish_start};
use super::plan::PlanStats;
use super::step::{propose, update};
use super::unit::UnitBox;
use crate::error::DdpError;
use crate::eval::Evaluator;
use nalgebra::{DMatrix, DVector};
use std::time::Instant;
use tasklevel_models::Adam;

/// Per-start optimiser state (normalised coordinates).
#[derive(Debug, Clone)]
pub(super) struct Start {
    pub(super) u: DVector<f64>,
    pub(super) j: f64,
    pub(super) g: DVector<f64>,
    pub(super) best_u: DVector<f64>,
    pub(super) best_j: f64,
    pub(super) step: f64,
    pub(super) active: bool,
    pub(super) converged: bool,
    pub(super) stall: usize,
    // Adam / AdaDelta accumulators.
    pub(super) m: DVector<f64>,
    pub(super) v: DVector<f64>,
    pub(super) t: i32,
    // Quasi-Newton state.
    pub(super) h: Option<DMatrix<f64>>,
    pub(super) dir: Option<DVector<f64>>,
    pub(super) reset: bool,
    // Finite-difference phase (gradient of the full J by central differences).
    pub(super) fd: bool,
    pub(super) needs_grad: bool,
}

/// One iteration's trial columns: `(start, first column, number of columns)` per start
/// that asked for any, and the unit points.
struct Trials {
    owners: Vec<(usize, usize, usize)>,
    points: Vec<DVector<f64>>,
}

/// The values of an iteration's trials and, for the columns that went through the
/// backward pass, their gradient columns.
struct TrialValues {
    values: Vec<f64>,
    grad_col: Vec<usize>,
    grad: DMatrix<f64>,
}

/// Runs the ascent from every point of `u0` and returns the index of the best start
/// and its best unit point.
pub(super) fn ascend(
    evaluator: &Evaluator<'_>,
    unit: &UnitBox,
    u0: Vec<DVector<f64>>,
    cfg: &DdpConfig,
    stats: &mut PlanStats,
    started: Instant,
) -> Result<(usize, DVector<f64>), DdpError> {
    // With exact moment gradients the backward pass is already the full J's gradient,
    // so the finite-difference phase would only repeat it.
    let exact = DdpConfig {
        fd_step: 0.0,
        ..cfg.clone()
    };
    let cfg = if evaluator.exact_gradient() {
        &exact
    } else {
        cfg
    };
    let mut starts = initial_starts(evaluator, unit, u0, cfg, stats)?;
    for _ in 0..cfg.max_iterations {
        if let Some(budget) = cfg.max_time
            && started.elapsed() >= budget
        {
            break;
        }
        let trials = collect_trials(&mut starts, cfg, unit.width());
        if trials.points.is_empty() {
            break;
        }
        let values = evaluate_trials(evaluator, unit, &starts, &trials, stats)?;
        absorb(&mut starts, cfg, unit, trials, values);
    }
    stats.converged = starts.iter().filter(|s| s.converged).count();
    let mut best = 0;
    for (i, s) in starts.iter().enumerate() {
        if s.best_j > starts[best].best_j {
            best = i;
        }
    }
    Ok((best, starts[best].best_u.clone()))
}

/// Evaluates the starting points with gradient and sets up each start.
fn initial_starts(
    evaluator: &Evaluator<'_>,
    unit: &UnitBox,
    u0: Vec<DVector<f64>>,
    cfg: &DdpConfig,
    stats: &mut PlanStats,
) -> Result<Vec<Start>, DdpError> {
    let p = unit.dim();
    let params0 = unit.to_params(&u0.iter().collect::<Vec<_>>());
    let (eval0, grad0) = evaluator.evaluate_with_gradient(&params0)?;
    stats.evaluations += u0.len();
    stats.batches += 1;
    if eval0.value.iter().all(|v| !v.is_finite()) {
        return Err(DdpError::Numerical(
            "every starting plan has a non-finite predicted value".into(),
        ));
    }
    let initial_step = match cfg.step {
        StepRule::QuasiNewton { initial, .. } | StepRule::Backtracking { initial, .. } => initial,
        StepRule::Adam(Adam { lr, .. }) | StepRule::AdaDelta { lr, .. } => lr,
    };
    Ok(u0
        .into_iter()
        .enumerate()
        .map(|(j, u)| {
            let jv = eval0.value[j];
            Start {
                g: unit.unit_grad(&grad0, j),
                best_u: u.clone(),
                best_j: jv,
                u,
                j: jv,
                step: initial_step,
                active: jv.is_finite(),
                converged: false,
                stall: 0,
                m: DVector::zeros(p),
                v: DVector::zeros(p),
                t: 0,
                h: None,
                dir: None,
                reset: false,
                fd: false,
                needs_grad: false,
            }
        })
        .collect())
}

/// The trials of every active start. A start in its finite-difference phase adds the
/// 2P neighbours of its trial (or only those of its current point when it still needs
/// a gradient there).
fn collect_trials(starts: &mut [Start], cfg: &DdpConfig, width: &DVector<f64>) -> Trials {
    let mut owners = Vec::new();
    let mut points: Vec<DVector<f64>> = Vec::new();
    let best_js: Vec<f64> = starts.iter().map(|s| s.best_j).collect();
    let neighbours =
        |u: &DVector<f64>| fd_points(u, cfg.fd_step, width).into_iter().map(|(p, _)| p);
    for (idx, st) in starts.iter_mut().enumerate() {
        if !st.active {
            continue;
        }
        let first = points.len();
        if st.fd && st.needs_grad {
            points.extend(neighbours(&st.u));
        } else {
            match propose(st, cfg, width) {
                Some(u) => {
                    let nb: Vec<DVector<f64>> = if st.fd {
                        neighbours(&u).collect()
                    } else {
                        Vec::new()
                    };
                    points.push(u);
                    points.extend(nb);
                }
                None => {
                    let rank = best_js.iter().filter(|b| **b > st.best_j).count();
                    finish_start(st, cfg, rank);
                    if st.active {
                        points.extend(neighbours(&st.u));
                    }
                }
            }
        }
        if points.len() > first {
            owners.push((idx, first, points.len() - first));
        } else if st.active && st.fd && st.needs_grad {
            // No free dimension to difference: nothing left to do.
            st.active = false;
            st.converged = true;
        }
    }
    if cfg.fixed_work {
        for (idx, st) in starts.iter().enumerate() {
            if !owners.iter().any(|o| o.0 == idx) {
                owners.push((idx, points.len(), 1));
                points.push(st.u.clone());
            }
        }
    }
    Trials { owners, points }
}

/// Columns whose backward-pass gradient is used go through one batch with tape and
/// backward pass; finite-difference columns through a forward-only batch.
fn evaluate_trials(
    evaluator: &Evaluator<'_>,
    unit: &UnitBox,
    starts: &[Start],
    trials: &Trials,
    stats: &mut PlanStats,
) -> Result<TrialValues, DdpError> {
    let n = trials.points.len();
    let mut needs_backward = vec![false; n];
    for &(idx, first, _) in &trials.owners {
        if !starts[idx].fd || !starts[idx].active {
            needs_backward[first] = true;
        }
    }
    let (bw, fw): (Vec<usize>, Vec<usize>) = (0..n).partition(|c| needs_backward[*c]);
    let columns =
        |cs: &[usize]| unit.to_params(&cs.iter().map(|c| &trials.points[*c]).collect::<Vec<_>>());
    let mut out = TrialValues {
        values: vec![f64::NEG_INFINITY; n],
        grad_col: vec![usize::MAX; n],
        grad: DMatrix::zeros(unit.dim(), 0),
    };
    if !bw.is_empty() {
        let (eval, g) = evaluator.evaluate_with_gradient(&columns(&bw))?;
        for (k, c) in bw.iter().enumerate() {
            out.values[*c] = eval.value[k];
            out.grad_col[*c] = k;
        }
        out.grad = g;
        stats.batches += 1;
    }
    if !fw.is_empty() {
        let eval = evaluator.evaluate(&columns(&fw))?;
        for (k, c) in fw.iter().enumerate() {
            out.values[*c] = eval.value[k];
        }
        stats.batches += 1;
    }
    stats.evaluations += n;
    stats.iterations += 1;
    Ok(out)
}

/// Lets every start accept or reject its trial.
fn absorb(starts: &mut [Start], cfg: &DdpConfig, unit: &UnitBox, trials: Trials, tv: TrialValues) {
    let width = unit.width();
    let best_js: Vec<f64> = starts.iter().map(|s| s.best_j).collect();
    for (idx, first, count) in trials.owners {
        let st = &mut starts[idx];
        if !st.active {
            // A stopped start re-evaluated for fixed work.
            continue;
        }
        if st.fd && st.needs_grad {
            st.g = fd_gradient(
                &st.u,
                cfg.fd_step,
                width,
                &tv.values[first..first + count],
                st.j,
            );
            st.needs_grad = false;
            continue;
        }
        let (u_new, j_new) = (trials.points[first].clone(), tv.values[first]);
        let g_new = if st.fd {
            fd_gradient(
                &u_new,
                cfg.fd_step,
                width,
                &tv.values[first + 1..first + count],
                j_new,
            )
        } else {
            unit.unit_grad(&tv.grad, tv.grad_col[first])
        };
        update(st, cfg, u_new, j_new, g_new);
        if !st.active && st.converged {
            let rank = best_js.iter().filter(|b| **b > st.best_j).count();
            finish_start(st, cfg, rank);
        }
    }
}
