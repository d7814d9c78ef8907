//! Propagation that carries each hidden unit's linear dependence on the input, h ≈ a +
//! T·(x − μ) + e: the linearisation (hard ReLU gates at μ, e = 0) and the low-rank plus
//! diagonal moments (gates Φ(α), e independent per unit with the unexplained variance).
//!
//! Batches: T of all inputs side by side, `h × d·n`, input i in columns i·d..(i+1)·d, so
//! a layer is one product W·T.

use crate::gemm::{Op, matmul};
use crate::mlp::Mlp;
use crate::propagation::{InputAdjoint, OutputAdjoint};
use crate::special::{MomentOut, SpecialFns, relu_moments_slice};
use nalgebra::DMatrix;

/// How a ReLU passes the input dependence on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Gate {
    /// The derivative at the pre-activation mean (the linearisation).
    Hard,
    /// E[ReLU'(p)] = Φ(α) (Stein's lemma: the regression of ReLU(p) on x).
    Soft(SpecialFns),
}

/// What the reverse pass needs of a soft hidden layer.
#[derive(Debug, Clone)]
struct SoftLayer {
    /// bᵢΣᵢbᵢᵀ per unit: the variance the input explains, `h × n`.
    q: DMatrix<f64>,
    /// Pre-activation mean and total variance, `h × n`.
    m: DMatrix<f64>,
    v: DMatrix<f64>,
    /// ∂mean/∂m (= Φ, the gate), ∂mean/∂v, ∂var/∂m, ∂var/∂v.
    derivs: [DMatrix<f64>; 4],
}

#[derive(Debug, Clone)]
struct Layer {
    /// Pre-activation regression on the input, `h × d·n`.
    b: DMatrix<f64>,
    /// The gate per unit, `h × n`.
    gate: DMatrix<f64>,
    soft: Option<SoftLayer>,
}

/// Tape of a tangent propagation.
#[derive(Debug, Clone)]
pub(crate) struct TangentTape {
    d: usize,
    n: usize,
    sigma: Vec<DMatrix<f64>>,
    layers: Vec<Layer>,
    /// The output's regression on the input, `out × d·n` (J for the linearisation).
    out_b: DMatrix<f64>,
}

fn step(z: f64) -> f64 {
    if z > 0.0 {
        1.0
    } else if z < 0.0 {
        0.0
    } else {
        0.5
    }
}

/// out[k, i·d + c] = g[k, i]·t[k, i·d + c].
fn scale_blocks(t: &DMatrix<f64>, g: &DMatrix<f64>, d: usize) -> DMatrix<f64> {
    let mut out = t.clone();
    for (c, mut col) in out.column_iter_mut().enumerate() {
        col.component_mul_assign(&g.column(c / d));
    }
    out
}

/// out[k, i] = Σ_c x[k, i·d + c]·y[k, i·d + c].
fn dot_blocks(x: &DMatrix<f64>, y: &DMatrix<f64>, d: usize, n: usize) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(x.nrows(), n);
    for c in 0..x.ncols() {
        let mut o = out.column_mut(c / d);
        o += x.column(c).component_mul(&y.column(c));
    }
    out
}

/// bᵢ·Σᵢ for every input, `h × d·n`.
fn times_sigma(b: &DMatrix<f64>, sigma: &[DMatrix<f64>], d: usize) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(b.nrows(), b.ncols());
    for (i, s) in sigma.iter().enumerate() {
        out.columns_mut(i * d, d)
            .copy_from(&(b.columns(i * d, d) * s));
    }
    out
}

/// The pre-activation regression of layer l: W_l·T (T = I for the input layer).
fn regress(net: &Mlp, l: usize, t: Option<&DMatrix<f64>>, d: usize, n: usize) -> DMatrix<f64> {
    match t {
        Some(t) => matmul(net.weight(l), Op::N, t, Op::N),
        None => {
            let w = net.weight(0);
            DMatrix::from_fn(w.nrows(), d * n, |k, c| w[(k, c % d)])
        }
    }
}

fn relu_moments(fns: SpecialFns, m: &DMatrix<f64>, v: &DMatrix<f64>) -> [DMatrix<f64>; 6] {
    let (h, n) = m.shape();
    let mut r: [DMatrix<f64>; 6] = std::array::from_fn(|_| DMatrix::zeros(h, n));
    let [mean, var, d0, d1, d2, d3] = &mut r;
    let mut out = MomentOut {
        mean: mean.as_mut_slice(),
        var: var.as_mut_slice(),
        derivs: Some([
            d0.as_mut_slice(),
            d1.as_mut_slice(),
            d2.as_mut_slice(),
            d3.as_mut_slice(),
        ]),
    };
    relu_moments_slice(fns, m.as_slice(), v.as_slice(), &mut out);
    r
}

/// One soft hidden layer: (next mean, gate, next residual variance, tape part).
fn soft_layer(
    fns: SpecialFns,
    m: DMatrix<f64>,
    b: &DMatrix<f64>,
    explained_elsewhere: Option<DMatrix<f64>>,
    sigma: &[DMatrix<f64>],
    d: usize,
) -> (DMatrix<f64>, DMatrix<f64>, SoftLayer) {
    let n = m.ncols();
    let q = dot_blocks(&times_sigma(b, sigma, d), b, d, n).map(|x| x.max(0.0));
    let v = match explained_elsewhere {
        Some(e) => &q + e,
        None => q.clone(),
    };
    let [mean, var, d0, d1, d2, d3] = relu_moments(fns, &m, &v);
    // Var[ReLU(p)] ≥ Φ²q by Cauchy–Schwarz; the max only absorbs rounding.
    let resid = DMatrix::from_fn(m.nrows(), n, |k, i| {
        (var[(k, i)] - d0[(k, i)] * d0[(k, i)] * q[(k, i)]).max(0.0)
    });
    let layer = SoftLayer {
        q,
        m,
        v,
        derivs: [d0, d1, d2, d3],
    };
    (mean, resid, layer)
}

/// Propagates N(μᵢ, Σᵢ) (normalised units) through `net`; returns E[y], Cov[y] and, with
/// `record`, the tape.
pub(crate) fn propagate(
    net: &Mlp,
    gate: Gate,
    mu: &DMatrix<f64>,
    sigma: Vec<DMatrix<f64>>,
    record: bool,
) -> (DMatrix<f64>, Vec<DMatrix<f64>>, Option<TangentTape>) {
    let (d, n) = mu.shape();
    let nl = net.num_layers();
    let mut a = mu.clone();
    let mut t: Option<DMatrix<f64>> = None;
    let mut resid: Option<DMatrix<f64>> = None;
    let mut layers = Vec::new();
    for l in 0..nl - 1 {
        let m = net.affine(l, &a);
        let b = regress(net, l, t.as_ref(), d, n);
        let (g, soft) = match gate {
            Gate::Hard => {
                a = m.map(|z| z.max(0.0));
                (m.map(step), None)
            }
            Gate::Soft(fns) => {
                let elsewhere = resid.take().map(|r| net.var_product(l, &r));
                let (mean, r, layer) = soft_layer(fns, m, &b, elsewhere, &sigma, d);
                a = mean;
                resid = Some(r);
                (layer.derivs[0].clone(), Some(layer))
            }
        };
        t = Some(scale_blocks(&b, &g, d));
        if record {
            layers.push(Layer { b, gate: g, soft });
        }
    }
    let mean = net.affine(nl - 1, &a);
    let out_b = regress(net, nl - 1, t.as_ref(), d, n);
    let mut cov = match &resid {
        Some(r) => net.output_covs(r),
        None => vec![DMatrix::zeros(net.output_dim(), net.output_dim()); n],
    };
    for (i, c) in cov.iter_mut().enumerate() {
        let ob = out_b.columns(i * d, d);
        *c += ob * &sigma[i] * ob.transpose();
    }
    let tape = record.then_some(TangentTape {
        d,
        n,
        sigma,
        layers,
        out_b,
    });
    (mean, cov, tape)
}

/// Adjoints entering the last hidden layer from the output covariance adjoints `gs`
/// (symmetric): of its regression (`h × d·n`) and, for the soft gate, of its residual
/// variances (`h × n`); adds Jᵀ G J-type terms to `sigma_bar`.
fn output_cov_adjoints(
    net: &Mlp,
    tape: &TangentTape,
    gs: &[DMatrix<f64>],
    sigma_bar: &mut [DMatrix<f64>],
) -> (DMatrix<f64>, DMatrix<f64>) {
    let (d, n) = (tape.d, tape.n);
    let mut ob_bar = DMatrix::zeros(tape.out_b.nrows(), d * n);
    for i in 0..n {
        let ob = tape.out_b.columns(i * d, d);
        let gob = &gs[i] * ob;
        sigma_bar[i] += ob.transpose() * &gob;
        ob_bar
            .columns_mut(i * d, d)
            .copy_from(&(gob * &tape.sigma[i] * 2.0));
    }
    let nl = net.num_layers();
    (
        net.transpose_product(nl - 1, &ob_bar),
        net.output_covs_adjoint(gs),
    )
}

/// The reverse pass of [`propagate`]: from ∂f/∂E[y] and (optionally) ∂f/∂Cov[y]
/// (symmetric) to ∂f/∂μ and ∂f/∂Σ.
pub(crate) fn backward(net: &Mlp, tape: &TangentTape, output: OutputAdjoint<'_>) -> InputAdjoint {
    let (g, cov_grad) = (output.mean, output.cov);
    let (d, n) = (tape.d, tape.n);
    let nl = net.num_layers();
    let mut sigma_bar = vec![DMatrix::zeros(d, d); n];
    let mut a_bar = net.transpose_product(nl - 1, g);
    let (mut t_bar, mut r_bar) = match cov_grad {
        Some(gs) => {
            let (t, r) = output_cov_adjoints(net, tape, gs, &mut sigma_bar);
            (Some(t), Some(r))
        }
        None => (None, None),
    };
    for l in (0..nl - 1).rev() {
        let layer = &tape.layers[l];
        let Some(soft) = &layer.soft else {
            // Hard gates are constant almost everywhere: only the mean path moves with μ,
            // and Σ enters only through J Σ Jᵀ at the output.
            let m_bar = a_bar.component_mul(&layer.gate);
            if l == 0 {
                return InputAdjoint {
                    mean: net.transpose_product(0, &m_bar),
                    cov: sigma_bar,
                };
            }
            a_bar = net.transpose_product(l, &m_bar);
            continue;
        };
        let (m_bar, v_bar, b_bar) = soft_layer_backward(
            layer,
            soft,
            &a_bar,
            t_bar.as_ref(),
            r_bar.as_ref(),
            tape,
            &mut sigma_bar,
        );
        if l == 0 {
            return InputAdjoint {
                mean: net.transpose_product(0, &m_bar),
                cov: sigma_bar,
            };
        }
        a_bar = net.transpose_product(l, &m_bar);
        t_bar = Some(net.transpose_product(l, &b_bar));
        r_bar = Some(net.var_transpose_product(l, &v_bar));
    }
    // Unreachable for nets with ≥ 1 hidden layer (checked at construction).
    InputAdjoint {
        mean: DMatrix::zeros(d, n),
        cov: sigma_bar,
    }
}

/// Reverse of [`soft_layer`] given the adjoints of its outputs (mean `a_bar`, regression
/// `t_bar`, residual variance `r_bar`): the adjoints of its pre-activation mean, of the
/// part of its variance that came from the layer below's residuals, and of its
/// pre-activation regression; adds the Σ adjoint of bΣbᵀ.
fn soft_layer_backward(
    layer: &Layer,
    soft: &SoftLayer,
    a_bar: &DMatrix<f64>,
    t_bar: Option<&DMatrix<f64>>,
    r_bar: Option<&DMatrix<f64>>,
    tape: &TangentTape,
    sigma_bar: &mut [DMatrix<f64>],
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let (d, n) = (tape.d, tape.n);
    let [d0, d1, d2, d3] = &soft.derivs;
    let (h, _) = d0.shape();
    // resid = var − Φ²q, next regression = Φ·b.
    let zero = DMatrix::zeros(h, n);
    let var_bar = r_bar.unwrap_or(&zero);
    let mut phi_bar = DMatrix::from_fn(h, n, |k, i| {
        -2.0 * d0[(k, i)] * soft.q[(k, i)] * var_bar[(k, i)]
    });
    let mut q_bar = DMatrix::from_fn(h, n, |k, i| -d0[(k, i)] * d0[(k, i)] * var_bar[(k, i)]);
    let mut b_bar = match t_bar {
        Some(tb) => {
            phi_bar += dot_blocks(tb, &layer.b, d, n);
            scale_blocks(tb, &layer.gate, d)
        }
        None => DMatrix::zeros(h, d * n),
    };
    // ∂Φ/∂m = φ/s = 2·∂mean/∂v; ∂Φ/∂v = −(m/v)·∂mean/∂v.
    let m_bar = DMatrix::from_fn(h, n, |k, i| {
        a_bar[(k, i)] * d0[(k, i)]
            + var_bar[(k, i)] * d2[(k, i)]
            + phi_bar[(k, i)] * 2.0 * d1[(k, i)]
    });
    let v_bar = DMatrix::from_fn(h, n, |k, i| {
        let v = soft.v[(k, i)];
        let dphi_dv = if v > 0.0 {
            -soft.m[(k, i)] / v * d1[(k, i)]
        } else {
            0.0
        };
        a_bar[(k, i)] * d1[(k, i)] + var_bar[(k, i)] * d3[(k, i)] + phi_bar[(k, i)] * dphi_dv
    });
    q_bar += &v_bar;
    // q = rows of bΣbᵀ.
    let bs = times_sigma(&layer.b, &tape.sigma, d);
    b_bar += scale_blocks(&bs, &(q_bar.clone() * 2.0), d);
    for (i, sb) in sigma_bar.iter_mut().enumerate() {
        let bi = layer.b.columns(i * d, d);
        let qb = DMatrix::from_fn(h, d, |k, c| q_bar[(k, i)] * bi[(k, c)]);
        *sb += bi.transpose() * qb;
    }
    (m_bar, v_bar, b_bar)
}
