//! The finite-difference phase: central differences of the full `J`, which the backward
//! pass (covariances held fixed) only approximates.

use super::config::{DdpConfig, StepRule};
use super::local::Start;
use nalgebra::DVector;
use tasklevel_models::Adam;

/// Ends a start's backward-pass phase: into the finite-difference phase if enabled,
/// else stopped.
pub(super) fn finish_start(st: &mut Start, cfg: &DdpConfig, rank: usize) {
    if cfg.fd_step > 0.0 && !st.fd && rank < cfg.fd_starts {
        st.fd = true;
        st.needs_grad = true;
        st.active = true;
        st.converged = false;
        st.h = None;
        st.dir = None;
        st.reset = false;
        st.stall = 0;
        st.step = match cfg.step {
            StepRule::QuasiNewton { .. } => 1.0,
            StepRule::Backtracking { initial, .. } => initial,
            StepRule::Adam(Adam { lr, .. }) | StepRule::AdaDelta { lr, .. } => lr,
        };
    } else {
        st.active = false;
        st.converged = true;
    }
}

/// The central-difference neighbours `u ± h·e_i` (clipped into the box) of the free
/// dimensions, with the dimension of each.
pub(super) fn fd_points(
    u: &DVector<f64>,
    h: f64,
    width: &DVector<f64>,
) -> Vec<(DVector<f64>, usize)> {
    let mut out = Vec::with_capacity(2 * u.len());
    for i in 0..u.len() {
        if width[i] <= 0.0 {
            continue;
        }
        for sign in [1.0, -1.0] {
            let mut p = u.clone();
            p[i] = (p[i] + sign * h).clamp(0.0, 1.0);
            out.push((p, i));
        }
    }
    out
}

/// The gradient from the values at [`fd_points`] (one-sided at a bound).
pub(super) fn fd_gradient(
    u: &DVector<f64>,
    h: f64,
    width: &DVector<f64>,
    values: &[f64],
    j: f64,
) -> DVector<f64> {
    let mut g = DVector::zeros(u.len());
    let mut k = 0;
    for i in 0..u.len() {
        if width[i] <= 0.0 {
            continue;
        }
        let (Some(vp), Some(vm)) = (values.get(k), values.get(k + 1)) else {
            break;
        };
        k += 2;
        let up = (u[i] + h).clamp(0.0, 1.0);
        let um = (u[i] - h).clamp(0.0, 1.0);
        let (vp, vm) = (
            if up == u[i] { j } else { *vp },
            if um == u[i] { j } else { *vm },
        );
        if up > um && vp.is_finite() && vm.is_finite() {
            g[i] = (vp - vm) / (up - um);
        }
    }
    g
}
