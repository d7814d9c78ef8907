//! Shared helpers of the integration tests and the benchmark: linear-Gaussian chains,
//! two-peak rewards and chains of trained stochastic NNs with the pouring dimensions.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

pub mod real;

use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::sync::Arc;
use tasklevel_ddp::{Bounds, Chain, Evaluator, LinearGaussianModel, QuadraticReward, Reward};
use tasklevel_models::{
    NnConfig, OnlineModel, Precision, SpecialFns, StochasticModel, StochasticNn,
};

/// Uniform matrix in [-s, s].
pub fn rand_mat(rng: &mut StdRng, r: usize, c: usize, s: f64) -> DMatrix<f64> {
    DMatrix::from_fn(r, c, |_, _| rng.random_range(-s..s))
}

/// A random symmetric positive semi-definite matrix `L Lᵀ · scale`.
pub fn rand_psd(rng: &mut StdRng, d: usize, scale: f64) -> DMatrix<f64> {
    let l = rand_mat(rng, d, d, 1.0);
    &l * l.transpose() * scale
}

pub fn linear(rng: &mut StdRng, din: usize, dout: usize, noise: f64) -> LinearGaussianModel {
    LinearGaussianModel::new(
        rand_mat(rng, dout, din, 1.0),
        DVector::from_fn(dout, |_, _| rng.random_range(-0.5..0.5)),
        rand_psd(rng, dout, noise),
    )
    .unwrap()
}

/// Sum of Gaussian bumps `Σ h_i exp(−|x − c_i|² / (2 w_i²))` with analytic derivatives.
#[derive(Debug, Clone)]
pub struct Bumps {
    pub peaks: Vec<(Vec<f64>, f64, f64)>,
}

impl Bumps {
    fn terms(&self, x: &[f64]) -> impl Iterator<Item = (f64, Vec<f64>, f64)> + '_ {
        let x = x.to_vec();
        self.peaks.iter().map(move |(c, h, w)| {
            let z: Vec<f64> = x.iter().zip(c).map(|(a, b)| a - b).collect();
            let r2: f64 = z.iter().map(|v| v * v).sum();
            (h * (-r2 / (2.0 * w * w)).exp(), z, *w)
        })
    }
}

impl Reward for Bumps {
    fn dim(&self) -> usize {
        self.peaks[0].0.len()
    }
    fn value(&self, x: &[f64]) -> f64 {
        self.terms(x).map(|(v, _, _)| v).sum()
    }
    fn gradient(&self, x: &[f64]) -> DVector<f64> {
        let mut g = DVector::zeros(x.len());
        for (v, z, w) in self.terms(x) {
            for i in 0..x.len() {
                g[i] -= v * z[i] / (w * w);
            }
        }
        g
    }
    fn hessian(&self, x: &[f64]) -> Option<DMatrix<f64>> {
        let d = x.len();
        let mut h = DMatrix::zeros(d, d);
        for (v, z, w) in self.terms(x) {
            let w2 = w * w;
            for i in 0..d {
                for j in 0..d {
                    let delta = if i == j { 1.0 } else { 0.0 };
                    h[(i, j)] += v * (z[i] * z[j] / (w2 * w2) - delta / w2);
                }
            }
        }
        Some(h)
    }
}

/// The pouring dimensions.
pub const DIMS: [usize; 5] = [2, 3, 5, 4, 2];
pub const ACTION_DIMS: [usize; 4] = [1, 2, 0, 0];

pub fn pour_bounds(n: usize) -> Option<Bounds> {
    match n {
        0 => Some(Bounds::new(vec![0.0], vec![1.0]).unwrap()),
        1 => Some(Bounds::new(vec![-0.5, -0.2], vec![0.5, 0.4]).unwrap()),
        _ => None,
    }
}

/// The pouring reward on x4: −100 (0.5 − x4₀)² − x4₁².
pub fn pour_reward() -> Arc<dyn Reward> {
    Arc::new(QuadraticReward::target(vec![0.5, 0.0], vec![100.0, 1.0]).unwrap())
}

/// A random smooth "true" process: y = B tanh(A x + a) + b.
#[derive(Debug, Clone)]
pub struct Teacher {
    a: DMatrix<f64>,
    a0: DVector<f64>,
    b: DMatrix<f64>,
    b0: DVector<f64>,
}

impl Teacher {
    pub fn new(rng: &mut StdRng, din: usize, dout: usize) -> Self {
        let h = 8;
        Self {
            a: rand_mat(rng, h, din, 2.0),
            a0: DVector::from_fn(h, |_, _| rng.random_range(-1.0..1.0)),
            b: rand_mat(rng, dout, h, 0.5),
            b0: DVector::from_fn(dout, |_, _| rng.random_range(-0.3..0.3)),
        }
    }
    pub fn eval(&self, x: &DVector<f64>) -> DVector<f64> {
        let z = (&self.a * x + &self.a0).map(f64::tanh);
        &self.b * z + &self.b0
    }
}

/// A chain with the pouring dimensions whose stage models are stochastic NNs
/// (`hidden` layers) trained on `rollouts` random rollouts of random teachers.
/// `max_updates` limits training (for large benchmark nets).
pub fn nn_chain(
    seed: u64,
    hidden: &[usize],
    rollouts: usize,
    max_updates: usize,
    precise: bool,
) -> Chain {
    nn_chain_in(seed, hidden, rollouts, max_updates, precise, Precision::F64)
}

/// [`nn_chain`] whose models predict with products in `precision`.
#[allow(dead_code)]
pub fn nn_chain_in(
    seed: u64,
    hidden: &[usize],
    rollouts: usize,
    max_updates: usize,
    precise: bool,
    precision: Precision,
) -> Chain {
    let mut rng = StdRng::seed_from_u64(seed);
    let teachers: Vec<Teacher> = (0..4)
        .map(|n| Teacher::new(&mut rng, DIMS[n] + ACTION_DIMS[n], DIMS[n + 1]))
        .collect();
    type Samples = (Vec<DVector<f64>>, Vec<DVector<f64>>);
    let mut data: Vec<Samples> = vec![(vec![], vec![]); 4];
    for _ in 0..rollouts {
        let mut x = DVector::from_fn(2, |_, _| rng.random_range(-1.0..1.0));
        for n in 0..4 {
            let mut inp = x.as_slice().to_vec();
            if let Some(b) = pour_bounds(n) {
                inp.extend(b.sample(&mut rng).iter());
            }
            let inp = DVector::from_vec(inp);
            let y = teachers[n]
                .eval(&inp)
                .map(|v| v + 0.02 * rng.random_range(-1.0..1.0));
            data[n].0.push(inp);
            data[n].1.push(y.clone());
            x = y;
        }
    }
    let mut b = Chain::builder(DIMS.to_vec()).reward(4, pour_reward());
    for n in 0..4 {
        let din = DIMS[n] + ACTION_DIMS[n];
        let mut cfg = NnConfig::fast(seed * 10 + n as u64);
        cfg.hidden = hidden.to_vec();
        cfg.train_mean.max_updates = max_updates;
        cfg.train_err.max_updates = max_updates;
        cfg.special = if precise {
            SpecialFns::Precise
        } else {
            SpecialFns::Fast
        };
        let mut nn = StochasticNn::new(din, DIMS[n + 1], cfg).unwrap();
        for (x, y) in data[n].0.iter().zip(&data[n].1) {
            nn.add_sample(x.as_slice(), y.as_slice()).unwrap();
        }
        nn.retrain().unwrap();
        nn.set_prediction_precision(precision);
        assert!(nn.is_predictable());
        let m: Arc<dyn StochasticModel> = Arc::new(nn);
        b = b.model(n, m);
        if let Some(bd) = pour_bounds(n) {
            b = b.action(n, bd);
        }
    }
    b.build().unwrap()
}

/// The gap of `j` below `best`, relative to `|best|`: `(best − j)/|best|`. Right for
/// negative returns too (J ≥ best − 1%·|best|), unlike `j ≥ 0.99·best`.
pub fn relative_gap(j: f64, best: f64) -> f64 {
    (best - j) / best.abs().max(1e-12)
}

/// Checks the backward pass's gradient of every column of `params` against central
/// differences of J (relative tolerance 1e-6); `what` names the case in a failure.
#[allow(dead_code)]
pub fn assert_gradient_matches_fd(ev: &Evaluator, params: &DMatrix<f64>, what: &str) {
    let (_, g) = ev.evaluate_with_gradient(params).expect("gradient");
    for j in 0..params.ncols() {
        for i in 0..params.nrows() {
            let h = 1e-6;
            let mut pp = params.clone();
            pp[(i, j)] += h;
            let jp = ev.evaluate(&pp).expect("evaluate").value[j];
            pp[(i, j)] -= 2.0 * h;
            let jm = ev.evaluate(&pp).expect("evaluate").value[j];
            let fd = (jp - jm) / (2.0 * h);
            assert!(
                (fd - g[(i, j)]).abs() < 1e-6 * (1.0 + fd.abs()),
                "{what} {i} {j}: {fd} vs {}",
                g[(i, j)]
            );
        }
    }
}
