//! Full-covariance propagation: each hidden layer's whole covariance is kept, the ReLU's
//! output moments are matched exactly for Gaussian pre-activations (bivariate second
//! moments per pair of units), and the reverse pass uses Price's theorem.

use crate::gemm::{Op, matmul};
use crate::mlp::Mlp;
use crate::propagation::bivariate::{
    QuadrantMoments, conditional_rectified_means, quadrant_moments,
};
use crate::propagation::{InputAdjoint, OutputAdjoint};
use crate::special::{ReluMoments, SpecialFns, relu_moments_fast, relu_moments_precise};
use nalgebra::DMatrix;

/// Beyond |α| = 8 a unit is open (linear) or shut for all but Φ(−8) ≈ 6e-16 of its
/// mass: its covariances then follow from Stein's lemma without a bivariate integral
/// (and without the cancellation E[r_k r_j] − E[r_k]E[r_j] suffers at large α).
const OPEN_ALPHA: f64 = 8.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Class {
    Shut,
    Open,
    Kink,
}

/// One hidden unit's pre-activation and its univariate ReLU moments.
#[derive(Debug, Clone, Copy)]
struct Unit {
    class: Class,
    m: f64,
    v: f64,
    s: f64,
    alpha: f64,
    r: ReluMoments,
}

fn units(fns: SpecialFns, m: &[f64], s: &DMatrix<f64>) -> Vec<Unit> {
    m.iter()
        .enumerate()
        .map(|(k, &m)| {
            let v = s[(k, k)].max(0.0);
            let sd = v.sqrt();
            let alpha = if sd > 0.0 { m / sd } else { 0.0 };
            let class = if sd == 0.0 {
                if m > 0.0 { Class::Open } else { Class::Shut }
            } else if alpha > OPEN_ALPHA {
                Class::Open
            } else if alpha < -OPEN_ALPHA {
                Class::Shut
            } else {
                Class::Kink
            };
            let r = match fns {
                SpecialFns::Fast => relu_moments_fast(m, v),
                SpecialFns::Precise => relu_moments_precise(m, v),
            };
            Unit {
                class,
                m,
                v,
                s: sd,
                alpha,
                r,
            }
        })
        .collect()
}

/// ∂Φ(α)/∂m and ∂Φ(α)/∂v of a unit.
fn gate_derivs(u: &Unit) -> (f64, f64) {
    let dm = 2.0 * u.r.dmean_dv;
    let dv = if u.v > 0.0 {
        -u.m / u.v * u.r.dmean_dv
    } else {
        0.0
    };
    (dm, dv)
}

fn kink_pair(u: &Unit, w: &Unit, cov: f64) -> QuadrantMoments {
    quadrant_moments(u.alpha, w.alpha, cov / (u.s * w.s))
}

/// Cov[ReLU(p_u), ReLU(p_w)] given Cov[p_u, p_w].
fn pair_cov(u: &Unit, w: &Unit, cov: f64) -> f64 {
    match (u.class, w.class) {
        (Class::Shut, _) | (_, Class::Shut) => 0.0,
        // Stein: Cov[p_u, ReLU(p_w)] = Φ(α_w)·Cov[p_u, p_w].
        (Class::Open, _) => w.r.dmean_dm * cov,
        (_, Class::Open) => u.r.dmean_dm * cov,
        (Class::Kink, Class::Kink) => {
            let q = kink_pair(u, w, cov);
            u.s * w.s * q.product(u.alpha, w.alpha) - u.r.mean * w.r.mean
        }
    }
}

/// Partial derivatives of [`pair_cov`] w.r.t. (m_u, m_w, S_uu, S_ww, S_uw).
fn pair_cov_grad(u: &Unit, w: &Unit, cov: f64) -> [f64; 5] {
    match (u.class, w.class) {
        (Class::Shut, _) | (_, Class::Shut) => [0.0; 5],
        (Class::Open, _) => {
            let (dm, dv) = gate_derivs(w);
            [0.0, cov * dm, 0.0, cov * dv, w.r.dmean_dm]
        }
        (_, Class::Open) => {
            let (dm, dv) = gate_derivs(u);
            [cov * dm, 0.0, cov * dv, 0.0, u.r.dmean_dm]
        }
        (Class::Kink, Class::Kink) => {
            let q = kink_pair(u, w, cov);
            let (w_given_u, u_given_w) =
                conditional_rectified_means(u.alpha, w.alpha, cov / (u.s * w.s));
            // Stein for the means, Price for the covariances: ∂E[f]/∂S_uw = E[∂²f/∂p_u∂p_w],
            // ∂E[f]/∂S_uu = ½E[∂²f/∂p_u²] = ½·pdf_u(0)·E[ReLU(p_w) | p_u = 0].
            [
                w.s * (q.ev + w.alpha * q.p) - u.r.dmean_dm * w.r.mean,
                u.s * (q.eu + u.alpha * q.p) - w.r.dmean_dm * u.r.mean,
                u.r.dmean_dv * (w.s * w_given_u - w.r.mean),
                w.r.dmean_dv * (u.s * u_given_w - u.r.mean),
                q.p,
            ]
        }
    }
}

/// Mean and covariance of ReLU(p), p ~ N(m, S).
fn relu_layer(fns: SpecialFns, m: &[f64], s: &DMatrix<f64>) -> (DMatrix<f64>, DMatrix<f64>) {
    let us = units(fns, m, s);
    let h = us.len();
    let mut c = DMatrix::zeros(h, h);
    for j in 0..h {
        c[(j, j)] = us[j].r.var;
        for k in 0..j {
            let x = pair_cov(&us[k], &us[j], s[(k, j)]);
            c[(k, j)] = x;
            c[(j, k)] = x;
        }
    }
    (DMatrix::from_fn(h, 1, |k, _| us[k].r.mean), c)
}

/// Reverse of [`relu_layer`]: adjoints of (m, S) from those of the output mean and
/// (symmetric) covariance.
fn relu_layer_backward(
    fns: SpecialFns,
    m: &[f64],
    s: &DMatrix<f64>,
    a_bar: &DMatrix<f64>,
    c_bar: &DMatrix<f64>,
) -> (DMatrix<f64>, DMatrix<f64>) {
    let us = units(fns, m, s);
    let h = us.len();
    let mut m_bar = DMatrix::zeros(h, 1);
    let mut s_bar = DMatrix::zeros(h, h);
    for j in 0..h {
        let r = &us[j].r;
        m_bar[j] += a_bar[j] * r.dmean_dm + c_bar[(j, j)] * r.dvar_dm;
        s_bar[(j, j)] += a_bar[j] * r.dmean_dv + c_bar[(j, j)] * r.dvar_dv;
        for k in 0..j {
            let wgt = c_bar[(k, j)] + c_bar[(j, k)];
            if wgt == 0.0 {
                continue;
            }
            let [dk, dj, dskk, dsjj, dskj] = pair_cov_grad(&us[k], &us[j], s[(k, j)]);
            m_bar[k] += wgt * dk;
            m_bar[j] += wgt * dj;
            s_bar[(k, k)] += wgt * dskk;
            s_bar[(j, j)] += wgt * dsjj;
            s_bar[(k, j)] += 0.5 * wgt * dskj;
            s_bar[(j, k)] += 0.5 * wgt * dskj;
        }
    }
    (m_bar, s_bar)
}

/// Tape of a full-covariance propagation: per input, per hidden layer, the
/// pre-activation mean and covariance (the reverse pass recomputes the rest).
#[derive(Debug, Clone)]
pub(crate) struct FullTape {
    fns: SpecialFns,
    pre: Vec<Vec<(Vec<f64>, DMatrix<f64>)>>,
}

/// W·C·Wᵀ.
fn congruence(w: &DMatrix<f64>, c: &DMatrix<f64>) -> DMatrix<f64> {
    matmul(&matmul(w, Op::N, c, Op::N), Op::N, w, Op::T)
}

/// Wᵀ·C·W.
fn congruence_t(w: &DMatrix<f64>, c: &DMatrix<f64>) -> DMatrix<f64> {
    matmul(&matmul(w, Op::T, c, Op::N), Op::N, w, Op::N)
}

/// Propagates N(μᵢ, Σᵢ) (normalised units) through `net` keeping full covariances.
pub(crate) fn propagate(
    net: &Mlp,
    mu: &DMatrix<f64>,
    sigma: Vec<DMatrix<f64>>,
    fns: SpecialFns,
    record: bool,
) -> (DMatrix<f64>, Vec<DMatrix<f64>>, Option<FullTape>) {
    let nl = net.num_layers();
    let mut mean = DMatrix::zeros(net.output_dim(), mu.ncols());
    let mut covs = Vec::with_capacity(mu.ncols());
    let mut pre = Vec::new();
    for (i, sig) in sigma.into_iter().enumerate() {
        let mut a = mu.columns(i, 1).into_owned();
        let mut c = sig;
        let mut layers = Vec::new();
        for l in 0..nl - 1 {
            let m = net.affine(l, &a);
            let s = congruence(net.weight(l), &c);
            (a, c) = relu_layer(fns, m.as_slice(), &s);
            if record {
                layers.push((m.as_slice().to_vec(), s));
            }
        }
        mean.set_column(i, &net.affine(nl - 1, &a).column(0));
        covs.push(congruence(net.weight(nl - 1), &c));
        pre.push(layers);
    }
    let tape = record.then_some(FullTape { fns, pre });
    (mean, covs, tape)
}

/// The reverse pass of [`propagate`].
pub(crate) fn backward(net: &Mlp, tape: &FullTape, output: OutputAdjoint<'_>) -> InputAdjoint {
    let (g, cov_grad) = (output.mean, output.cov);
    let nl = net.num_layers();
    let wl = net.weight(nl - 1);
    let d = net.input_dim();
    let mut mean = DMatrix::zeros(d, tape.pre.len());
    let mut cov = Vec::with_capacity(tape.pre.len());
    for (i, layers) in tape.pre.iter().enumerate() {
        let mut a_bar = matmul(wl, Op::T, &g.columns(i, 1).into_owned(), Op::N);
        let mut c_bar = match cov_grad {
            Some(gs) => congruence_t(wl, &gs[i]),
            None => DMatrix::zeros(wl.ncols(), wl.ncols()),
        };
        for l in (0..nl - 1).rev() {
            let (m, s) = &layers[l];
            let (m_bar, s_bar) = relu_layer_backward(tape.fns, m, s, &a_bar, &c_bar);
            a_bar = matmul(net.weight(l), Op::T, &m_bar, Op::N);
            c_bar = congruence_t(net.weight(l), &s_bar);
        }
        mean.set_column(i, &a_bar.column(0));
        cov.push(c_bar);
    }
    InputAdjoint { mean, cov }
}
