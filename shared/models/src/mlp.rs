//! A ReLU multilayer perceptron (linear output) on column-major batches: deterministic
//! forward, one training step (forward, dropout, backward, optimiser), a whole retrain
//! with the original's stopping rule, Gaussian moment propagation (ARCHITECTURE.md, “Stochastic network”) with a
//! tape, and the vector-Jacobian product of the propagated mean.

use crate::gemm::{Op, PackedMatrix, Precision, gemm, gemm_packed, matmul, matmul_packed};
use crate::propagation::{InputAdjoint, OutputAdjoint};
use crate::special::{MomentOut, SpecialFns, relu_moments_slice, relu_moments_slice_f32};
use crate::train::{LossMaf, NetTrainStats, OptimizerState, TrainConfig};
use crate::{BatchCov, ModelError};
use nalgebra::DMatrix;
use rand::Rng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Loss of a training step; both are averaged over all output elements of the batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loss {
    /// Σ (y − t)² / (n·out).
    Squared,
    /// (Σ max(0,d)² + β Σ min(0,d)²) / (n·out), d = t − y: under-prediction costs 1/β more.
    Asymmetric {
        /// β ≥ 0: weight of the squared error where the output exceeds the target
        /// (d < 0); where it falls short the weight is 1.
        neg_weight: f64,
    },
}

/// A mini-batch with its targets and how its loss is taken: inputs `x` (`in × n`),
/// targets `t` (`out × n`), the loss, and the dropout probability of hidden units (0: none).
#[derive(Debug, Clone, Copy)]
pub struct LossBatch<'a> {
    /// Inputs, one column per sample.
    pub x: &'a DMatrix<f64>,
    /// Targets, one column per sample.
    pub t: &'a DMatrix<f64>,
    /// The loss averaged over the batch.
    pub loss: Loss,
    /// Probability of dropping a hidden unit in this pass, in [0, 1).
    pub dropout: f64,
    /// L2 penalty `λ/2 ‖W‖²` on every weight matrix (not the biases) added to the loss's
    /// gradient of the update (0: none). Not part of the returned loss.
    pub weight_decay: f64,
}

/// Weights and biases of an MLP. `w[l]` is `sizes[l+1] × sizes[l]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Mlp {
    sizes: Vec<usize>,
    w: Vec<DMatrix<f64>>,
    b: Vec<Vec<f64>>,
    /// The caches below are rebuilt by [`Mlp::refresh`]; predictions read them, training
    /// reads `w` itself (the caches are stale while the weights move).
    ///
    /// W packed for the forward products.
    #[serde(skip)]
    wp: Vec<PackedMatrix>,
    /// W∘W per layer (variance propagation).
    #[serde(skip)]
    w2: Vec<PackedMatrix>,
    /// Rows W_L[j,·]∘W_L[k,·] for j ≤ k (output covariance as one product).
    #[serde(skip)]
    out_pairs: PackedMatrix,
    /// Transposes of W and W∘W: the VJP's products then take the fast plain-product
    /// kernel instead of the dot-product one.
    #[serde(skip)]
    wt: Vec<PackedMatrix>,
    #[serde(skip)]
    w2t: Vec<PackedMatrix>,
    /// Number format of the prediction products (not saved: a choice of the reader).
    #[serde(skip)]
    precision: Precision,
}

/// How the variance path enters the gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum GradientMode {
    /// Exact gradient of `E[y]` through the mean and variance paths.
    #[default]
    Exact,
    /// The original code's gradient: mean path only, Wᵀ·diag(Φ)·…
    MeanPathOnly,
}

/// What a propagation recorded for the VJP.
#[derive(Debug, Clone)]
pub struct PropTape {
    /// Batch size.
    pub n: usize,
    /// Inputs were deterministic: the variance path is identically zero.
    pub deterministic: bool,
    /// The gradient the tape was recorded for; covariance adjoints need
    /// [`GradientMode::Exact`].
    pub mode: GradientMode,
    /// Per hidden layer: [∂mean/∂m, ∂mean/∂v, ∂var/∂m, ∂var/∂v] (only the first when
    /// the variance path is not needed).
    layers: Vec<Vec<DMatrix<f64>>>,
}

/// Result of a moment propagation.
#[derive(Debug, Clone)]
pub struct Propagated {
    /// `E[y]`, `out × n`.
    pub mean: DMatrix<f64>,
    /// Variances of the last hidden layer, `h × n` (`None` for deterministic inputs).
    pub last_var: Option<DMatrix<f64>>,
    /// What the VJP needs (`None` when the propagation was asked to record nothing).
    pub tape: Option<PropTape>,
}

/// Reusable buffers of a training step.
#[derive(Debug, Default, Clone)]
pub struct TrainScratch {
    /// Activations per layer (`h[0]` = the input batch).
    h: Vec<DMatrix<f64>>,
    /// ReLU'·dropout-mask per hidden layer.
    mask: Vec<DMatrix<f64>>,
    /// Gradients flowing back per layer output.
    d: Vec<DMatrix<f64>>,
    gw: Vec<DMatrix<f64>>,
    gb: Vec<Vec<f64>>,
    /// One block of columns of ∂W (fused gradient-and-update path).
    gblk: Vec<f64>,
    xb: DMatrix<f64>,
    tb: DMatrix<f64>,
}

fn resize(m: &mut DMatrix<f64>, r: usize, c: usize) {
    if m.shape() != (r, c) {
        *m = DMatrix::zeros(r, c);
    }
}

impl Mlp {
    /// Random initialisation: weights N(0, 1/fan_in), biases U[lo, hi].
    pub fn new(sizes: &[usize], bias: (f64, f64), rng: &mut StdRng) -> Result<Self, ModelError> {
        if sizes.len() < 3 || sizes.contains(&0) {
            return Err(ModelError::Invalid {
                what: "layer sizes",
                why: format!("need input, ≥ 1 hidden and output layer, all > 0; got {sizes:?}"),
            });
        }
        if !matches!(
            bias.0.partial_cmp(&bias.1),
            Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
        ) {
            return Err(ModelError::Invalid {
                what: "bias init range",
                why: format!("{bias:?}"),
            });
        }
        let mut w = Vec::new();
        let mut b = Vec::new();
        for l in 0..sizes.len() - 1 {
            let (fin, fout) = (sizes[l], sizes[l + 1]);
            let normal =
                Normal::new(0.0, (1.0 / fin as f64).sqrt()).map_err(|e| ModelError::Invalid {
                    what: "weight init",
                    why: e.to_string(),
                })?;
            w.push(DMatrix::from_fn(fout, fin, |_, _| normal.sample(rng)));
            b.push(
                (0..fout)
                    .map(|_| {
                        if bias.1 > bias.0 {
                            rng.random_range(bias.0..bias.1)
                        } else {
                            bias.0
                        }
                    })
                    .collect(),
            );
        }
        let mut net = Self {
            sizes: sizes.to_vec(),
            w,
            b,
            wp: Vec::new(),
            w2: Vec::new(),
            out_pairs: PackedMatrix::default(),
            wt: Vec::new(),
            w2t: Vec::new(),
            precision: Precision::F64,
        };
        net.refresh();
        Ok(net)
    }

    /// Layer sizes, input first.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// Input dimension (size of the first layer).
    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    /// Output dimension (size of the last layer).
    pub fn output_dim(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// Number of weight layers.
    pub fn num_layers(&self) -> usize {
        self.w.len()
    }

    /// Weight matrix of layer `l`.
    pub fn weight(&self, l: usize) -> &DMatrix<f64> {
        &self.w[l]
    }

    /// Bias of layer `l`.
    pub fn bias(&self, l: usize) -> &[f64] {
        &self.b[l]
    }

    /// Mutable access to layer `l` (call [`refresh`](Self::refresh) afterwards).
    pub fn layer_mut(&mut self, l: usize) -> (&mut DMatrix<f64>, &mut Vec<f64>) {
        (&mut self.w[l], &mut self.b[l])
    }

    /// Lengths of the parameter tensors in optimiser order (w0, b0, w1, b1, …).
    pub fn param_lens(&self) -> Vec<usize> {
        self.w
            .iter()
            .zip(&self.b)
            .flat_map(|(w, b)| [w.len(), b.len()])
            .collect()
    }

    /// Number format of the prediction products.
    pub fn prediction_precision(&self) -> Precision {
        self.precision
    }

    /// Sets the number format of the prediction products (forward, moment propagation
    /// and its VJP; training stays in f64) and repacks the weights.
    pub fn set_prediction_precision(&mut self, precision: Precision) {
        if precision != self.precision {
            self.precision = precision;
            self.refresh();
        }
    }

    /// The ReLU moments of a propagation: in [`Precision::F32`] with the fast special
    /// functions, their exp and erfc in f32 as well.
    fn relu_moments(&self, fns: SpecialFns, m: &[f64], v: &[f64], out: &mut MomentOut<'_>) {
        if self.precision == Precision::F32 && fns == SpecialFns::Fast {
            relu_moments_slice_f32(m, v, out);
        } else {
            relu_moments_slice(fns, m, v, out);
        }
    }

    /// Rebuilds the derived caches after the weights changed or after decoding.
    pub fn refresh(&mut self) {
        let pack = |a: DMatrix<f64>| PackedMatrix::with_precision(a, self.precision);
        let w2: Vec<DMatrix<f64>> = self.w.iter().map(|w| w.map(|x| x * x)).collect();
        self.wp = self.w.iter().cloned().map(pack).collect();
        self.wt = self.w.iter().map(|w| pack(w.transpose())).collect();
        self.w2t = w2.iter().map(|w| pack(w.transpose())).collect();
        self.w2 = w2.into_iter().map(pack).collect();
        let wl = &self.w[self.w.len() - 1];
        let (out, h) = wl.shape();
        let npairs = out * (out + 1) / 2;
        let mut p = DMatrix::zeros(npairs, h);
        let mut r = 0;
        for j in 0..out {
            for k in 0..=j {
                for c in 0..h {
                    p[(r, c)] = wl[(j, c)] * wl[(k, c)];
                }
                r += 1;
            }
        }
        self.out_pairs = pack(p);
    }

    /// Checks shapes and finiteness (used after decoding).
    pub fn validate(&self) -> Result<(), String> {
        if self.sizes.len() < 3 || self.sizes.contains(&0) {
            return Err(format!("bad layer sizes {:?}", self.sizes));
        }
        if self.w.len() != self.sizes.len() - 1 || self.b.len() != self.w.len() {
            return Err("layer count does not match sizes".into());
        }
        for l in 0..self.w.len() {
            if self.w[l].shape() != (self.sizes[l + 1], self.sizes[l])
                || self.b[l].len() != self.sizes[l + 1]
            {
                return Err(format!("layer {l} has the wrong shape"));
            }
            if self.w[l].iter().chain(&self.b[l]).any(|x| !x.is_finite()) {
                return Err(format!("layer {l} holds a non-finite parameter"));
            }
        }
        Ok(())
    }

    /// C = W_l·X + b_l (bias broadcast over columns).
    fn affine_into(&self, l: usize, x: &DMatrix<f64>, out: &mut DMatrix<f64>) {
        let n = x.ncols();
        resize(out, self.sizes[l + 1], n);
        for mut col in out.column_iter_mut() {
            col.copy_from_slice(&self.b[l]);
        }
        gemm(1.0, &self.w[l], Op::N, x, Op::N, 1.0, out);
    }

    /// [`affine_into`](Self::affine_into) from the packed weights (predictions only;
    /// the same results).
    fn packed_affine_into(&self, l: usize, x: &DMatrix<f64>, out: &mut DMatrix<f64>) {
        let n = x.ncols();
        resize(out, self.sizes[l + 1], n);
        for mut col in out.column_iter_mut() {
            col.copy_from_slice(&self.b[l]);
        }
        gemm_packed(1.0, &self.wp[l], x, 1.0, out);
    }

    /// Deterministic forward pass of a batch (`in × n` → `out × n`).
    pub fn forward(&self, x: &DMatrix<f64>) -> DMatrix<f64> {
        let mut h = x.clone();
        let mut z = DMatrix::zeros(0, 0);
        for l in 0..self.w.len() {
            self.packed_affine_into(l, &h, &mut z);
            if l + 1 < self.w.len() {
                z.apply(|v| *v = v.max(0.0));
            }
            std::mem::swap(&mut h, &mut z);
        }
        h
    }

    /// One mini-batch update. Returns the batch loss (before the update).
    pub fn train_step(
        &mut self,
        batch: LossBatch<'_>,
        opt: &mut OptimizerState,
        s: &mut TrainScratch,
        rng: &mut StdRng,
    ) -> f64 {
        let decay = batch.weight_decay;
        let l = self.forward_loss(batch, s, rng);
        // Layer by layer from the top: gradient, the input gradient with the old weights,
        // then the update (while this layer's data are still in cache).
        opt.begin_step();
        let fused = crate::simd::level() != crate::simd::Level::Base;
        for layer in (0..self.w.len()).rev() {
            if fused {
                self.backward_update_layer(layer, s, opt, decay);
                continue;
            }
            self.backward_layer(layer, s);
            if decay > 0.0 {
                for (g, w) in s.gw[layer].iter_mut().zip(self.w[layer].iter()) {
                    *g += decay * w;
                }
            }
            opt.update(
                2 * layer,
                self.w[layer].as_mut_slice(),
                s.gw[layer].as_slice(),
            );
            opt.update(2 * layer + 1, &mut self.b[layer], &s.gb[layer]);
        }
        l
    }

    /// [`backward_layer`](Self::backward_layer) and the optimiser update of layer `l`
    /// fused: the weight gradient is computed a block of columns at a time into a small
    /// buffer and applied at once, while the block, W's columns and the optimiser state
    /// are in L1. The whole ∂W is never written (for [8,200,200,200,5] it is 660 kB of
    /// stores and loads per step on top of W and two states that already exceed L2).
    /// Same arithmetic per element as the unfused path, so bit-identical results.
    fn backward_update_layer(
        &mut self,
        l: usize,
        s: &mut TrainScratch,
        opt: &mut OptimizerState,
        decay: f64,
    ) {
        let n = s.h[0].ncols();
        let (wr, wc) = self.w[l].shape();
        self.bias_and_input_grad(l, s);
        // Blocks of ~2k elements (16 kB), a multiple of 8 columns: then every block but
        // the last starts and ends on an 8-element boundary (same vector/scalar split as a
        // whole-tensor update).
        let nc = ((2048 / wr.max(1)) / 8 * 8).max(8);
        s.gblk.resize(wr * nc.min(wc), 0.0);
        let (h, d) = (s.h[l].as_slice(), s.d[l + 1].as_slice());
        let w = self.w[l].as_mut_slice();
        let mut c0 = 0;
        while c0 < wc {
            let cols = nc.min(wc - c0);
            let blk = &mut s.gblk[..wr * cols];
            // ∂W[:, c0..c0+cols] = D·H[c0..c0+cols, :]ᵀ: B(p, q) = H[c0 + q, p].
            let done = crate::gemm::axpy_slices(wr, n, cols, d, &h[c0..], wc, 1, blk);
            debug_assert!(done, "fused path needs a SIMD level");
            if decay > 0.0 {
                for (g, w) in blk.iter_mut().zip(&w[c0 * wr..(c0 + cols) * wr]) {
                    *g += decay * w;
                }
            }
            opt.update_part(2 * l, c0 * wr, &mut w[c0 * wr..(c0 + cols) * wr], blk);
            c0 += cols;
        }
        opt.update(2 * l + 1, &mut self.b[l], &s.gb[l]);
    }

    /// Gradient of layer `l`'s weights and bias from the last [`loss_grad`](Self::loss_grad).
    pub fn scratch_grad<'a>(&self, s: &'a TrainScratch, l: usize) -> (&'a DMatrix<f64>, &'a [f64]) {
        (&s.gw[l], &s.gb[l])
    }

    /// Loss of a batch and its gradient (left in the scratch), with dropout when > 0.
    pub fn loss_grad(&self, batch: LossBatch<'_>, s: &mut TrainScratch, rng: &mut StdRng) -> f64 {
        let l = self.forward_loss(batch, s, rng);
        for layer in (0..self.w.len()).rev() {
            self.backward_layer(layer, s);
        }
        l
    }

    /// Forward pass with dropout, loss, and the loss gradient w.r.t. the output.
    fn forward_loss(&self, batch: LossBatch<'_>, s: &mut TrainScratch, rng: &mut StdRng) -> f64 {
        let LossBatch {
            x,
            t,
            loss,
            dropout,
            ..
        } = batch;
        let nl = self.w.len();
        let n = x.ncols();
        s.h.resize_with(nl + 1, || DMatrix::zeros(0, 0));
        s.mask.resize_with(nl, || DMatrix::zeros(0, 0));
        s.d.resize_with(nl + 1, || DMatrix::zeros(0, 0));
        s.gw.resize_with(nl, || DMatrix::zeros(0, 0));
        s.gb.resize_with(nl, Vec::new);
        resize(&mut s.h[0], x.nrows(), n);
        s.h[0].copy_from(x);
        let keep_scale = 1.0 / (1.0 - dropout);
        for l in 0..nl {
            let (lo, hi) = s.h.split_at_mut(l + 1);
            self.affine_into(l, &lo[l], &mut hi[0]);
            if l + 1 < nl {
                let z = &mut hi[0];
                let mask = &mut s.mask[l];
                resize(mask, z.nrows(), n);
                let zs = z.as_mut_slice();
                let ms = mask.as_mut_slice();
                if dropout > 0.0 {
                    for i in 0..zs.len() {
                        let keep = rng.random::<f64>() >= dropout;
                        let g = if zs[i] > 0.0 && keep { keep_scale } else { 0.0 };
                        ms[i] = g;
                        zs[i] *= g;
                    }
                } else {
                    for i in 0..zs.len() {
                        let g = if zs[i] > 0.0 { 1.0 } else { 0.0 };
                        ms[i] = g;
                        zs[i] *= g;
                    }
                }
            }
        }
        // Loss and its gradient w.r.t. the output.
        let y = &s.h[nl];
        let out = y.nrows();
        let cnt = (n * out).max(1) as f64;
        resize(&mut s.d[nl], out, n);
        let mut total = 0.0;
        {
            let ys = y.as_slice();
            let ts = t.as_slice();
            let ds = s.d[nl].as_mut_slice();
            match loss {
                Loss::Squared => {
                    for i in 0..ys.len() {
                        let e = ys[i] - ts[i];
                        total += e * e;
                        ds[i] = 2.0 * e / cnt;
                    }
                }
                Loss::Asymmetric { neg_weight } => {
                    for i in 0..ys.len() {
                        let d = ts[i] - ys[i];
                        let wgt = if d > 0.0 { 1.0 } else { neg_weight };
                        total += wgt * d * d;
                        ds[i] = -2.0 * wgt * d / cnt;
                    }
                }
            }
        }
        total / cnt
    }

    /// Gradients of layer `l` and the gradient flowing into its input (masked by the
    /// layer below's ReLU and dropout), from `s.d[l + 1]`.
    fn backward_layer(&self, l: usize, s: &mut TrainScratch) {
        let (wr, wc) = self.w[l].shape();
        resize(&mut s.gw[l], wr, wc);
        gemm(1.0, &s.d[l + 1], Op::N, &s.h[l], Op::T, 0.0, &mut s.gw[l]);
        self.bias_and_input_grad(l, s);
    }

    /// Bias gradient of layer `l` and the gradient flowing into its input (with the
    /// current, not yet updated, weights), from `s.d[l + 1]`.
    fn bias_and_input_grad(&self, l: usize, s: &mut TrainScratch) {
        let n = s.h[0].ncols();
        let (wr, wc) = self.w[l].shape();
        let gb = &mut s.gb[l];
        gb.clear();
        gb.resize(wr, 0.0);
        for col in s.d[l + 1].column_iter() {
            for (g, v) in gb.iter_mut().zip(col.iter()) {
                *g += v;
            }
        }
        if l > 0 {
            let (dlo, dhi) = s.d.split_at_mut(l + 1);
            let dl = &mut dlo[l];
            resize(dl, wc, n);
            gemm(1.0, &self.w[l], Op::T, &dhi[0], Op::N, 0.0, dl);
            for (d, m) in dl.as_mut_slice().iter_mut().zip(s.mask[l - 1].as_slice()) {
                *d *= m;
            }
        }
    }

    /// Retrains on all data `x` (`in × N`), `t` (`out × N`) with the given schedule:
    /// epochs of shuffled mini-batches until the stopping rule or `max_updates`.
    /// Caches are refreshed at the end.
    pub fn train(
        &mut self,
        x: &DMatrix<f64>,
        t: &DMatrix<f64>,
        cfg: &TrainConfig,
        loss: Loss,
        opt: &mut OptimizerState,
        rng: &mut StdRng,
    ) -> Result<NetTrainStats, ModelError> {
        let n = x.ncols();
        if n == 0 || t.ncols() != n {
            return Err(ModelError::Invalid {
                what: "training data",
                why: format!("{} inputs and {} targets", n, t.ncols()),
            });
        }
        if !opt.fits(&self.param_lens()) {
            *opt = OptimizerState::new(opt.config, &self.param_lens());
        }
        let bs = cfg.batch_size.min(n).max(1);
        let mut maf = LossMaf::new(cfg.maf_alpha, cfg.stop_stddev_init * cfg.stop_stddev);
        let mut scratch = TrainScratch::default();
        let mut perm: Vec<usize> = (0..n).collect();
        let mut updates = 0usize;
        let mut sum_loss = 0.0;
        let mut converged = false;
        'outer: while updates < cfg.max_updates {
            perm.shuffle(rng);
            for chunk in perm.chunks(bs) {
                let m = chunk.len();
                resize(&mut scratch.xb, x.nrows(), m);
                resize(&mut scratch.tb, t.nrows(), m);
                for (j, &i) in chunk.iter().enumerate() {
                    scratch.xb.set_column(j, &x.column(i));
                    scratch.tb.set_column(j, &t.column(i));
                }
                let (xb, tb) = (
                    std::mem::take(&mut scratch.xb),
                    std::mem::take(&mut scratch.tb),
                );
                let batch = LossBatch {
                    x: &xb,
                    t: &tb,
                    loss,
                    dropout: cfg.dropout,
                    weight_decay: cfg.weight_decay,
                };
                let l = self.train_step(batch, opt, &mut scratch, rng);
                scratch.xb = xb;
                scratch.tb = tb;
                if !l.is_finite() {
                    self.refresh();
                    return Err(ModelError::Numerical(format!(
                        "training loss became {l} after {updates} updates"
                    )));
                }
                updates += 1;
                sum_loss += l;
                if updates.is_multiple_of(cfg.check_every) {
                    maf.update(sum_loss / cfg.check_every as f64);
                    sum_loss = 0.0;
                    if maf.stddev() < cfg.stop_stddev {
                        converged = true;
                        break 'outer;
                    }
                }
                if updates >= cfg.max_updates {
                    break 'outer;
                }
            }
        }
        self.refresh();
        if let Err(e) = self.validate() {
            return Err(ModelError::Numerical(format!("after training: {e}")));
        }
        Ok(NetTrainStats {
            updates,
            loss: maf.mean(),
            converged,
        })
    }

    /// Propagates N(μ_i, Σ_i) through the net (diagonal approximation after the first
    /// layer). `record`: what the tape must hold (`None`: no tape).
    pub fn propagate(
        &self,
        mu: &DMatrix<f64>,
        cov: &BatchCov,
        fns: SpecialFns,
        record: Option<GradientMode>,
    ) -> Propagated {
        let nl = self.w.len();
        let n = mu.ncols();
        let mut m = DMatrix::zeros(0, 0);
        self.packed_affine_into(0, mu, &mut m);
        let mut v: Option<DMatrix<f64>> = match cov {
            BatchCov::Zero => None,
            BatchCov::Diagonal(vd) => Some(matmul_packed(&self.w2[0], vd)),
            BatchCov::Full(list) => {
                let w = &self.w[0];
                let mut v = DMatrix::zeros(w.nrows(), n);
                let mut tmp = DMatrix::zeros(w.nrows(), w.ncols());
                for (i, sig) in list.iter().enumerate() {
                    gemm(1.0, w, Op::N, sig, Op::N, 0.0, &mut tmp);
                    for r in 0..w.nrows() {
                        let mut acc = 0.0;
                        for c in 0..w.ncols() {
                            acc += tmp[(r, c)] * w[(r, c)];
                        }
                        v[(r, i)] = acc.max(0.0);
                    }
                }
                Some(v)
            }
        };
        let deterministic = v.is_none();
        let mut layers = Vec::new();
        let mut last_var = None;
        for l in 0..nl - 1 {
            let h = m.nrows();
            let mut a = DMatrix::zeros(h, n);
            match v.take() {
                None => {
                    let mut phi = if record.is_some() {
                        DMatrix::zeros(h, n)
                    } else {
                        DMatrix::zeros(0, 0)
                    };
                    for (i, (&z, o)) in m.as_slice().iter().zip(a.as_mut_slice()).enumerate() {
                        *o = z.max(0.0);
                        if record.is_some() {
                            phi.as_mut_slice()[i] = if z > 0.0 {
                                1.0
                            } else if z < 0.0 {
                                0.0
                            } else {
                                0.5
                            };
                        }
                    }
                    if record.is_some() {
                        layers.push(vec![phi]);
                    }
                    last_var = None;
                }
                Some(vv) => {
                    let mut u = DMatrix::zeros(h, n);
                    let want = match record {
                        None => 0,
                        Some(GradientMode::MeanPathOnly) => 1,
                        Some(GradientMode::Exact) => 4,
                    };
                    let mut d: Vec<DMatrix<f64>> = Vec::new();
                    if want > 0 {
                        let mut d4: [DMatrix<f64>; 4] =
                            std::array::from_fn(|_| DMatrix::zeros(h, n));
                        let [d0, d1, d2, d3] = &mut d4;
                        let mut out = MomentOut {
                            mean: a.as_mut_slice(),
                            var: u.as_mut_slice(),
                            derivs: Some([
                                d0.as_mut_slice(),
                                d1.as_mut_slice(),
                                d2.as_mut_slice(),
                                d3.as_mut_slice(),
                            ]),
                        };
                        self.relu_moments(fns, m.as_slice(), vv.as_slice(), &mut out);
                        d = Vec::from(d4);
                    } else {
                        let mut out = MomentOut {
                            mean: a.as_mut_slice(),
                            var: u.as_mut_slice(),
                            derivs: None,
                        };
                        self.relu_moments(fns, m.as_slice(), vv.as_slice(), &mut out);
                    }
                    if want > 0 {
                        d.truncate(want);
                        layers.push(d);
                    }
                    if l + 1 < nl - 1 {
                        v = Some(matmul_packed(&self.w2[l + 1], &u));
                    } else {
                        last_var = Some(u);
                    }
                }
            }
            self.packed_affine_into(l + 1, &a, &mut m);
        }
        Propagated {
            mean: m,
            last_var,
            tape: record.map(|mode| PropTape {
                n,
                deterministic,
                mode,
                layers,
            }),
        }
    }

    /// Output covariances W_L·diag(u_i)·W_Lᵀ for each column of the last hidden layer's
    /// variances `u` (`h × n`).
    pub fn output_covs(&self, u: &DMatrix<f64>) -> Vec<DMatrix<f64>> {
        let out = self.output_dim();
        let pairs = matmul_packed(&self.out_pairs, u);
        (0..u.ncols())
            .map(|i| {
                let mut c = DMatrix::zeros(out, out);
                let mut r = 0;
                for j in 0..out {
                    for k in 0..=j {
                        let x = pairs[(r, i)];
                        c[(j, k)] = x;
                        c[(k, j)] = x;
                        r += 1;
                    }
                }
                c
            })
            .collect()
    }

    /// Adjoints of the last hidden layer's variances `u` from adjoints of the output
    /// covariances [`output_covs`](Self::output_covs) gives (`n` symmetric `out × out`):
    /// `h × n`, ∂f/∂u_k = w_kᵀ G w_k with w_k the k-th column of W_L.
    pub fn output_covs_adjoint(&self, gs: &[DMatrix<f64>]) -> DMatrix<f64> {
        let out = self.output_dim();
        let mut gp = DMatrix::zeros(out * (out + 1) / 2, gs.len());
        for (i, g) in gs.iter().enumerate() {
            let mut r = 0;
            for j in 0..out {
                for k in 0..=j {
                    gp[(r, i)] = if j == k {
                        g[(j, j)]
                    } else {
                        g[(j, k)] + g[(k, j)]
                    };
                    r += 1;
                }
            }
        }
        matmul(self.out_pairs.matrix(), Op::T, &gp, Op::N)
    }

    /// W_l·X + b_l for a batch.
    pub(crate) fn affine(&self, l: usize, x: &DMatrix<f64>) -> DMatrix<f64> {
        let mut out = DMatrix::zeros(0, 0);
        self.packed_affine_into(l, x, &mut out);
        out
    }

    /// (W_l∘W_l)·X: how independent variances of layer l's inputs add up.
    pub(crate) fn var_product(&self, l: usize, x: &DMatrix<f64>) -> DMatrix<f64> {
        matmul_packed(&self.w2[l], x)
    }

    /// W_lᵀ·X. Wide batches: a plain product on the cached transpose (fastest kernel);
    /// one or two columns: dot products on W itself, so the transpose need not be pulled
    /// into cache (the products are memory-bound then).
    pub(crate) fn transpose_product(&self, l: usize, x: &DMatrix<f64>) -> DMatrix<f64> {
        if x.ncols() <= 2 {
            matmul(&self.w[l], Op::T, x, Op::N)
        } else {
            matmul_packed(&self.wt[l], x)
        }
    }

    /// (W_l∘W_l)ᵀ·X, as [`transpose_product`](Self::transpose_product).
    pub(crate) fn var_transpose_product(&self, l: usize, x: &DMatrix<f64>) -> DMatrix<f64> {
        if x.ncols() <= 2 {
            matmul(self.w2[l].matrix(), Op::T, x, Op::N)
        } else {
            matmul_packed(&self.w2t[l], x)
        }
    }

    /// `gᵢᵀ ∂E[yᵢ]/∂μᵢ` for each column, following a tape of [`propagate`](Self::propagate).
    pub fn vjp(&self, tape: &PropTape, g: &DMatrix<f64>) -> DMatrix<f64> {
        self.diag_backward(tape, g, None).0
    }

    /// The reverse pass of [`propagate`](Self::propagate) with adjoints of the output
    /// mean and (optionally) of the output covariances (symmetric): ∂f/∂μᵢ and ∂f/∂Σᵢ.
    /// Needs the exact gradient mode (the mean-path-only tape has no variance path).
    pub(crate) fn vjp_moments(
        &self,
        tape: &PropTape,
        output: OutputAdjoint<'_>,
    ) -> Result<InputAdjoint, ModelError> {
        let (g, cov_grad) = (output.mean, output.cov);
        if tape.mode == GradientMode::MeanPathOnly {
            return Err(ModelError::Unsupported(
                "covariance adjoints need the exact gradient mode, the tape was recorded \
                 with the mean-path-only gradient"
                    .into(),
            ));
        }
        let gu_top = cov_grad.map(|gs| self.output_covs_adjoint(gs));
        let (mean, gv0) = self.diag_backward(tape, g, gu_top);
        let d = self.input_dim();
        let w0 = &self.w[0];
        // The first layer's variances are diag(W₀ Σ W₀ᵀ).
        let cov = (0..tape.n)
            .map(|i| match &gv0 {
                Some(gv) => {
                    let scaled = DMatrix::from_fn(w0.nrows(), d, |r, c| gv[(r, i)] * w0[(r, c)]);
                    w0.transpose() * scaled
                }
                None => DMatrix::zeros(d, d),
            })
            .collect();
        Ok(InputAdjoint { mean, cov })
    }

    /// Reverse pass through the diagonal propagation, from the output mean's adjoint `g`
    /// and the last hidden layer's variance adjoint `gu_top`: the input mean's adjoint and
    /// the first layer's pre-activation variance adjoint (when any variance path exists).
    fn diag_backward(
        &self,
        tape: &PropTape,
        g: &DMatrix<f64>,
        gu_top: Option<DMatrix<f64>>,
    ) -> (DMatrix<f64>, Option<DMatrix<f64>>) {
        let nl = self.w.len();
        let mut ga = self.transpose_product(nl - 1, g);
        let mut gu: Option<DMatrix<f64>> = gu_top;
        let use_var = tape.mode == GradientMode::Exact && !tape.deterministic;
        for l in (0..nl - 1).rev() {
            let d = &tape.layers[l];
            let mut gm = ga.component_mul(&d[0]);
            let mut gv = None;
            if use_var {
                let mut gvv = ga.component_mul(&d[1]);
                if let Some(gu) = &gu {
                    for i in 0..gm.len() {
                        gm.as_mut_slice()[i] += d[2].as_slice()[i] * gu.as_slice()[i];
                        gvv.as_mut_slice()[i] += d[3].as_slice()[i] * gu.as_slice()[i];
                    }
                }
                gv = Some(gvv);
            } else if let Some(gu) = &gu {
                // Zero variance: ∂mean/∂v = ∂var/∂m = 0 and ∂var/∂v = Φ = the step.
                gv = Some(gu.component_mul(&d[0]));
            }
            if l == 0 {
                return (self.transpose_product(0, &gm), gv);
            }
            ga = self.transpose_product(l, &gm);
            gu = gv.map(|gv| self.var_transpose_product(l, &gv));
        }
        // Unreachable for nets with ≥ 1 hidden layer (checked at construction).
        (DMatrix::zeros(self.input_dim(), g.ncols()), None)
    }

    /// Reparameterises for a change of input/output standardisation so that the raw-unit
    /// function stays the same: input x_n = (x − μ)/σ, output y = σ_y·y_n + μ_y.
    /// `out_shift`: whether the output is shifted by its mean (false for the error net,
    /// which only scales).
    #[allow(clippy::too_many_arguments)]
    pub fn restandardise(
        &mut self,
        old_in: (&[f64], &[f64]),
        new_in: (&[f64], &[f64]),
        old_out: (&[f64], &[f64]),
        new_out: (&[f64], &[f64]),
        out_shift: bool,
    ) {
        // First layer: W' = W·diag(σ_new/σ_old), b' = b + W·((μ_new − μ_old)/σ_old).
        let (w, b) = (&mut self.w[0], &mut self.b[0]);
        for c in 0..w.ncols() {
            // An input that never varied has an infinite scale: the net ignored it, so
            // its weights start from 0 once it varies.
            let (shift, scale) = match (old_in.1[c].is_finite(), new_in.1[c].is_finite()) {
                (true, true) => (
                    (new_in.0[c] - old_in.0[c]) / old_in.1[c],
                    new_in.1[c] / old_in.1[c],
                ),
                // Now ignored: the net keeps its value at the new mean.
                (true, false) => ((new_in.0[c] - old_in.0[c]) / old_in.1[c], 0.0),
                (false, true) => (0.0, 0.0),
                (false, false) => (0.0, 1.0),
            };
            for r in 0..w.nrows() {
                b[r] += w[(r, c)] * shift;
                w[(r, c)] *= scale;
            }
        }
        // Last layer: y = σ_o(W h + b) + μ_o = σ_n(W' h + b') + μ_n.
        let last = self.w.len() - 1;
        let (w, b) = (&mut self.w[last], &mut self.b[last]);
        for r in 0..w.nrows() {
            let ratio = old_out.1[r] / new_out.1[r];
            for c in 0..w.ncols() {
                w[(r, c)] *= ratio;
            }
            b[r] = if out_shift {
                (old_out.1[r] * b[r] + old_out.0[r] - new_out.0[r]) / new_out.1[r]
            } else {
                b[r] * ratio
            };
        }
        self.refresh();
    }
}
