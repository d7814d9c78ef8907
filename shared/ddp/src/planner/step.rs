//! One start's step of projected gradient ascent: the trial point of each update rule
//! and the acceptance, backtracking and quasi-Newton update.

use super::config::{DdpConfig, StepRule};
use super::local::Start;
use nalgebra::{DMatrix, DVector};
use tasklevel_models::Adam;

/// The gradient with the components that push out of the box at an active bound
/// removed.
pub(super) fn projected(u: &DVector<f64>, g: &DVector<f64>, width: &DVector<f64>) -> DVector<f64> {
    DVector::from_fn(u.len(), |i, _| {
        let gi = g[i];
        if width[i] <= 0.0 || (u[i] <= 0.0 && gi < 0.0) || (u[i] >= 1.0 && gi > 0.0) {
            0.0
        } else {
            gi
        }
    })
}

pub(super) fn clip_unit(u: &mut DVector<f64>, width: &DVector<f64>) {
    for (i, v) in u.iter_mut().enumerate() {
        *v = if width[i] > 0.0 {
            v.clamp(0.0, 1.0)
        } else {
            0.0
        };
    }
}

/// The trial point of an active start, or `None` when it has converged.
pub(super) fn propose(
    st: &mut Start,
    cfg: &DdpConfig,
    width: &DVector<f64>,
) -> Option<DVector<f64>> {
    let pg = projected(&st.u, &st.g, width);
    let pg_norm = pg.norm();
    if pg_norm <= cfg.gradient_tolerance || !pg_norm.is_finite() {
        return None;
    }
    let mut u = match cfg.step {
        StepRule::Backtracking { .. } => {
            if st.step <= cfg.step_tolerance {
                return None;
            }
            &st.u + &pg * (st.step / pg_norm)
        }
        StepRule::QuasiNewton {
            initial, max_step, ..
        } => {
            let dir = match &st.dir {
                Some(d) => d.clone(),
                None => {
                    let d = qn_direction(st, &pg, initial, max_step);
                    st.dir = Some(d.clone());
                    d
                }
            };
            let len = dir.amax() * st.step;
            if len <= cfg.step_tolerance {
                if st.reset || st.h.is_none() {
                    return None;
                }
                // The quasi-Newton direction failed: restart from the gradient once.
                st.h = None;
                st.reset = true;
                st.step = 1.0;
                let d = qn_direction(st, &pg, initial, max_step);
                st.dir = Some(d.clone());
                &st.u + d
            } else {
                &st.u + dir * st.step
            }
        }
        StepRule::Adam(Adam {
            lr,
            beta1,
            beta2,
            eps,
        }) => {
            st.t += 1;
            st.m = &st.m * beta1 + &pg * (1.0 - beta1);
            st.v = &st.v * beta2 + pg.component_mul(&pg) * (1.0 - beta2);
            let mc = 1.0 - beta1.powi(st.t);
            let vc = 1.0 - beta2.powi(st.t);
            let step = DVector::from_fn(pg.len(), |i, _| {
                lr * (st.m[i] / mc) / ((st.v[i] / vc).sqrt() + eps)
            });
            &st.u + step
        }
        StepRule::AdaDelta { rho, eps, lr } => {
            st.m = &st.m * rho + pg.component_mul(&pg) * (1.0 - rho);
            let dx = DVector::from_fn(pg.len(), |i, _| {
                ((st.v[i] + eps).sqrt() / (st.m[i] + eps).sqrt()) * pg[i]
            });
            st.v = &st.v * rho + dx.component_mul(&dx) * (1.0 - rho);
            &st.u + dx * lr
        }
    };
    clip_unit(&mut u, width);
    let moved = (&u - &st.u).amax();
    if moved <= cfg.step_tolerance || moved == 0.0 {
        return None;
    }
    Some(u)
}

/// The quasi-Newton ascent direction on the free variables, scaled so that the first
/// trial (step 1) moves at most `max_step`.
fn qn_direction(st: &Start, pg: &DVector<f64>, initial: f64, max_step: f64) -> DVector<f64> {
    let mut d = match &st.h {
        Some(h) => {
            let mut d = h * pg;
            for i in 0..d.len() {
                if pg[i] == 0.0 {
                    d[i] = 0.0;
                }
            }
            if d.dot(pg) <= 0.0 {
                pg * (initial / pg.norm())
            } else {
                d
            }
        }
        None => pg * (initial / pg.norm()),
    };
    let amax = d.amax();
    if amax > max_step {
        d *= max_step / amax;
    }
    d
}

pub(super) fn update(
    st: &mut Start,
    cfg: &DdpConfig,
    u_new: DVector<f64>,
    j_new: f64,
    g_new: DVector<f64>,
) {
    let improvement = j_new - st.j;
    // A trial that changes J by no more than the tolerance (accepted or not) counts
    // towards stopping.
    let small = improvement.abs() <= cfg.value_tolerance * (1.0 + st.j.abs());
    st.stall = if small { st.stall + 1 } else { 0 };
    match cfg.step {
        StepRule::Backtracking {
            grow,
            shrink,
            max_step,
            ..
        } => {
            if j_new.is_finite() && j_new > st.j {
                st.u = u_new;
                st.j = j_new;
                st.g = g_new;
                st.step = (st.step * grow).min(max_step);
            } else {
                st.step *= shrink;
            }
        }
        StepRule::QuasiNewton { shrink, .. } => {
            let s = &u_new - &st.u;
            let armijo = j_new >= st.j + 1e-4 * st.g.dot(&s);
            if j_new.is_finite() && j_new > st.j && armijo {
                // Minimisation of f = −J: y = ∇f(new) − ∇f(old) = −(g_new − g_old).
                let y = &st.g - &g_new;
                let sy = s.dot(&y);
                if sy > 1e-12 * s.norm() * y.norm() && sy > 0.0 {
                    let n = s.len();
                    let h =
                        st.h.take()
                            .unwrap_or_else(|| DMatrix::identity(n, n) * (sy / y.dot(&y)));
                    let rho = 1.0 / sy;
                    let hy = &h * &y;
                    let yhy = y.dot(&hy);
                    // H⁺ = H − ρ(s yᵀH + H y sᵀ) + (ρ² yᵀHy + ρ) s sᵀ.
                    let h_new = &h - (&s * hy.transpose() + &hy * s.transpose()) * rho
                        + (&s * s.transpose()) * (rho * rho * yhy + rho);
                    st.h = Some(h_new);
                }
                st.u = u_new;
                st.j = j_new;
                st.g = g_new;
                st.step = 1.0;
                st.dir = None;
                st.reset = false;
            } else {
                st.step *= shrink;
            }
        }
        StepRule::Adam(_) | StepRule::AdaDelta { .. } => {
            if j_new.is_finite() {
                st.u = u_new;
                st.j = j_new;
                st.g = g_new;
            } else {
                st.active = false;
            }
        }
    }
    if st.j > st.best_j {
        st.best_j = st.j;
        st.best_u = st.u.clone();
    }
    if st.stall >= cfg.patience.max(1) {
        st.active = false;
        st.converged = true;
    }
}
