//! Benchmarks of the stochastic NN on the net [8, 200, 200, 200, 5] (f64, one
//! thread): one training step (batch 10 and 64), propagation (mean, variance, output
//! covariance, error net) + exact VJP for a batch of 32, and propagation of one input.
//! After criterion's report each figure is printed again as a median with its FLOP count
//! (matrix products only) and GFLOP/s. `NN_BENCH_FILTER=mode` times the propagation
//! modes (one input, batch 32, batch 32 with each VJP) on the accuracy table's nets.
//! `-- --peers [--reps N]` times only the figures `benches/peers.sh` sets beside the
//! JAX peer (the same work as its figures, timed the same way), one `peer` line each.

#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../../../benches/peers_flags.rs"]
mod peers_flags;

use criterion::{Criterion, criterion_group};
use nalgebra::DMatrix;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::hint::black_box;
use std::time::{Duration, Instant};
use tasklevel_models::gemm::{Op, gemm};
use tasklevel_models::mlp::{Loss, LossBatch, Mlp, TrainScratch};
use tasklevel_models::monte_carlo::fresh_nn;
use tasklevel_models::train::{OptimizerConfig, OptimizerState};
use tasklevel_models::{
    BatchCov, GaussianBatch, GradientMode, NnConfig, OnlineModel, PropagationMode, SpecialFns,
    StochasticModel, StochasticNn, TrainConfig,
};
use tasklevel_models::{OutputAdjoint, Precision};

const SIZES: [usize; 5] = [8, 200, 200, 200, 5];

/// Weights of the layers (one multiply-add each per sample and product).
fn weights() -> usize {
    SIZES.windows(2).map(|w| w[0] * w[1]).sum()
}

/// FLOPs of a training step: forward W·X, backward dW = D·Xᵀ and dX = Wᵀ·D (not for the
/// input layer).
fn train_flops(n: usize) -> f64 {
    let p = weights();
    (2 * n * (3 * p - SIZES[0] * SIZES[1])) as f64
}

/// FLOPs of propagation + exact VJP: mean net forward (W·μ), variance (W∘W)·v for every
/// layer but the output, output covariance pairs, error net forward, VJP through W and
/// W∘W (not into the input layer's variance).
fn prop_flops(n: usize, with_vjp: bool) -> f64 {
    let p = weights();
    let last_hidden = SIZES[SIZES.len() - 2];
    let out = SIZES[SIZES.len() - 1];
    let var_path: usize = SIZES
        .windows(2)
        .take(SIZES.len() - 2)
        .map(|w| w[0] * w[1])
        .sum();
    let pairs = out * (out + 1) / 2 * last_hidden;
    let fwd = p + var_path + pairs + p;
    let vjp = if with_vjp {
        p + (var_path - SIZES[0] * SIZES[1])
    } else {
        0
    };
    (2 * n * (fwd + vjp)) as f64
}

fn net(seed: u64) -> Mlp {
    let mut rng = StdRng::seed_from_u64(seed);
    Mlp::new(&SIZES, (-1.0, 1.0), &mut rng).unwrap()
}

fn trained_model() -> StochasticNn {
    let mut cfg = NnConfig::paper(1);
    cfg.train_mean = TrainConfig {
        max_updates: 20,
        ..TrainConfig::paper()
    };
    cfg.train_err = cfg.train_mean.clone();
    let mut m = StochasticNn::new(SIZES[0], SIZES[4], cfg).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    for _ in 0..20 {
        let x: Vec<f64> = (0..8).map(|_| rng.random_range(-1.0..1.0)).collect();
        let y: Vec<f64> = (0..5).map(|j| x[j].sin() + x[j + 3]).collect();
        m.add_sample(&x, &y).unwrap();
    }
    m.retrain().unwrap();
    m
}

fn batch(d: usize, n: usize, seed: u64) -> GaussianBatch {
    let mut rng = StdRng::seed_from_u64(seed);
    GaussianBatch {
        mean: DMatrix::from_fn(d, n, |_, _| rng.random_range(-1.0..1.0)),
        cov: BatchCov::Diagonal(DMatrix::from_fn(d, n, |_, _| rng.random_range(0.001..0.05))),
    }
}

struct Case {
    name: &'static str,
    flops: f64,
    target_us: f64,
    run: Box<dyn FnMut()>,
}

fn cases() -> Vec<Case> {
    let mut v = Vec::new();
    for (n, target, opt, dropout, tag) in [
        (
            10,
            150.0,
            OptimizerConfig::paper(),
            0.01,
            "train step b10 (AdaDelta, dropout 0.01)",
        ),
        (
            10,
            150.0,
            OptimizerConfig::adam(1e-3),
            0.0,
            "train step b10 (Adam, no dropout)",
        ),
        (
            64,
            600.0,
            OptimizerConfig::paper(),
            0.01,
            "train step b64 (AdaDelta, dropout 0.01)",
        ),
    ] {
        let mut m = net(1);
        let mut rng = StdRng::seed_from_u64(2);
        let x = DMatrix::from_fn(8, n, |_, _| rng.random_range(-1.0..1.0));
        let t = DMatrix::from_fn(5, n, |_, _| rng.random_range(-1.0..1.0));
        let mut o = OptimizerState::new(opt, &m.param_lens());
        let mut s = TrainScratch::default();
        v.push(Case {
            name: tag,
            flops: train_flops(n),
            target_us: target,
            run: Box::new(move || {
                let batch = LossBatch {
                    x: &x,
                    t: &t,
                    loss: Loss::Squared,
                    dropout,
                    weight_decay: 0.0,
                };
                black_box(m.train_step(batch, &mut o, &mut s, &mut rng));
            }),
        });
    }
    let model = std::sync::Arc::new(trained_model());
    {
        let m = model.clone();
        let b = batch(8, 32, 5);
        let g = DMatrix::from_element(5, 32, 1.0);
        v.push(Case {
            name: "propagate + exact VJP b32",
            flops: prop_flops(32, true),
            target_us: 600.0,
            run: Box::new(move || {
                let (p, tape) = m.predict_with_tape(&b).unwrap();
                black_box(p);
                black_box(m.vjp_mean(&tape, &g).unwrap());
            }),
        });
    }
    {
        let m = model.clone();
        let b = batch(8, 1, 6);
        v.push(Case {
            name: "propagate one input",
            flops: prop_flops(1, false),
            target_us: 60.0,
            run: Box::new(move || {
                black_box(m.predict(&b).unwrap());
            }),
        });
    }
    {
        let m = model.clone();
        let b = batch(8, 1, 7);
        let g = DMatrix::from_element(5, 1, 1.0);
        v.push(Case {
            name: "propagate + exact VJP one input",
            flops: prop_flops(1, true),
            target_us: f64::NAN,
            run: Box::new(move || {
                let (p, tape) = m.predict_with_tape(&b).unwrap();
                black_box(p);
                black_box(m.vjp_mean(&tape, &g).unwrap());
            }),
        });
    }
    // Components of a training step (batch 10), for the profile.
    let mut rng = StdRng::seed_from_u64(9);
    let w = DMatrix::from_fn(200, 200, |_, _| rng.random_range(-1.0..1.0));
    let x = DMatrix::from_fn(200, 10, |_, _| rng.random_range(-1.0..1.0));
    {
        let (w, x) = (w.clone(), x.clone());
        let mut c = DMatrix::zeros(200, 10);
        v.push(Case {
            name: "part: W·X 200×200×10",
            flops: 2.0 * 200.0 * 200.0 * 10.0,
            target_us: f64::NAN,
            run: Box::new(move || gemm(1.0, &w, Op::N, &x, Op::N, 0.0, black_box(&mut c))),
        });
    }
    {
        let w = w.clone();
        let x = DMatrix::from_fn(200, 32, |_, _| rng.random_range(-1.0..1.0));
        let mut c = DMatrix::zeros(200, 32);
        v.push(Case {
            name: "part: W·X 200×200×32",
            flops: 2.0 * 200.0 * 200.0 * 32.0,
            target_us: f64::NAN,
            run: Box::new(move || gemm(1.0, &w, Op::N, &x, Op::N, 0.0, black_box(&mut c))),
        });
    }
    {
        let (d, h) = (x.clone(), x.clone());
        let mut c = DMatrix::zeros(200, 200);
        v.push(Case {
            name: "part: dW = D·Hᵀ 200×10×200",
            flops: 2.0 * 200.0 * 200.0 * 10.0,
            target_us: f64::NAN,
            run: Box::new(move || gemm(1.0, &d, Op::N, &h, Op::T, 0.0, black_box(&mut c))),
        });
    }
    {
        let (w, d) = (w.clone(), x.clone());
        let mut c = DMatrix::zeros(200, 10);
        v.push(Case {
            name: "part: dX = Wᵀ·D 200×200×10",
            flops: 2.0 * 200.0 * 200.0 * 10.0,
            target_us: f64::NAN,
            run: Box::new(move || gemm(1.0, &w, Op::T, &d, Op::N, 0.0, black_box(&mut c))),
        });
    }
    for (name, cfg) in [
        (
            "part: AdaDelta update 82600 params",
            OptimizerConfig::paper(),
        ),
        (
            "part: Adam update 82600 params",
            OptimizerConfig::adam(1e-3),
        ),
    ] {
        let n = weights() + 605;
        let mut p = vec![0.1; n];
        let g = vec![0.01; n];
        let mut o = OptimizerState::new(cfg, &[n]);
        v.push(Case {
            name,
            flops: f64::NAN,
            target_us: f64::NAN,
            run: Box::new(move || {
                o.begin_step();
                o.update(0, black_box(&mut p), &g);
            }),
        });
    }
    v
}

/// Each propagation mode on fresh 5 → 4 nets: one input, a batch of 32, and a batch of
/// 32 followed by `vjp_mean` and by `vjp_moments` (mean and covariance adjoints).
fn mode_cases() -> Vec<Case> {
    let mut v = Vec::new();
    for (label, hidden) in [
        ("1×64", &[64][..]),
        ("3×64", &[64, 64, 64]),
        ("3×200", &[200, 200, 200]),
    ] {
        let (fresh, _) = fresh_nn(5, 4, hidden, 7).unwrap();
        for mode in PropagationMode::ALL {
            let mut m = fresh.clone();
            m.set_propagation(mode);
            let m = std::sync::Arc::new(m);
            let (one, b32) = (batch(5, 1, 8), batch(5, 32, 9));
            let g = DMatrix::from_element(4, 32, 1.0);
            let gs = vec![DMatrix::from_element(4, 4, 0.1); 32];
            let name = |what: &str| -> &'static str {
                Box::leak(format!("mode {mode} {label}: {what}").into_boxed_str())
            };
            let mut add = |what: &str, run: Box<dyn FnMut()>| {
                v.push(Case {
                    name: name(what),
                    flops: f64::NAN,
                    target_us: f64::NAN,
                    run,
                })
            };
            let mm = m.clone();
            add(
                "one input",
                Box::new(move || drop(black_box(mm.predict(&one).unwrap()))),
            );
            let (mm, bb) = (m.clone(), b32.clone());
            add(
                "b32",
                Box::new(move || drop(black_box(mm.predict(&bb).unwrap()))),
            );
            let (mm, bb, gg) = (m.clone(), b32.clone(), g.clone());
            add(
                "b32 + vjp_mean",
                Box::new(move || {
                    let (_, t) = mm.predict_with_tape(&bb).unwrap();
                    black_box(mm.vjp_mean(&t, &gg).unwrap());
                }),
            );
            add(
                "b32 + vjp_moments",
                Box::new(move || {
                    let (_, t) = m.predict_with_tape(&b32).unwrap();
                    black_box(
                        m.vjp_moments(&t, OutputAdjoint::of_moments(&g, &gs))
                            .unwrap(),
                    );
                }),
            );
        }
    }
    v
}

fn bench(c: &mut Criterion) {
    for mut case in cases() {
        c.bench_function(case.name, |b| b.iter(&mut case.run));
    }
}

/// Time this thread has spent on a CPU (ns), from `clock_gettime(CLOCK_THREAD_CPUTIME_ID)`:
/// unlike wall time it does not count the time the scheduler gave to other processes,
/// which on this shared 2-core machine is often more than half. (/proc/thread-self/
/// schedstat, used before, is only brought up to date at scheduler ticks: ±4 ms per
/// reading, which made 20 ms blocks read anywhere from 0 to 2× their true time.)
#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
fn cpu_ns() -> Option<u64> {
    #[repr(C)]
    struct Timespec {
        sec: i64,
        nsec: i64,
    }
    unsafe extern "C" {
        fn clock_gettime(clk: i32, ts: *mut Timespec) -> i32;
    }
    const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
    let mut ts = Timespec { sec: 0, nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec (two i64 on x86-64 Linux); the call
    // writes only into it.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then(|| ts.sec as u64 * 1_000_000_000 + ts.nsec as u64)
}

#[cfg(not(target_os = "linux"))]
fn cpu_ns() -> Option<u64> {
    None
}

/// Our own medians over repeated timed blocks (wall and on-CPU time), printed with
/// FLOPs and GFLOP/s.
fn summary() {
    println!(
        "\nsummary (31 blocks of ~20 ms, 7 blocks of one call for calls over 100 ms; wall = elapsed, cpu = this thread on a CPU; FLOPs = matrix products only; GFLOP/s at the cpu median):"
    );
    println!(
        "{:<48} {:>9} {:>8} {:>9} {:>8} {:>8} {:>8} {:>12}",
        "case", "wall med", "wall min", "cpu med", "cpu min", "MFLOP", "GFLOP/s", "target (cpu)"
    );
    let filter = std::env::var("NN_BENCH_FILTER").unwrap_or_default();
    let mut all = cases();
    if filter.is_empty() || filter.contains("mode") {
        all.extend(mode_cases());
    }
    for mut case in all.into_iter().filter(|c| c.name.contains(filter.as_str())) {
        // Warm up and size a block to ~20 ms.
        let t0 = Instant::now();
        let mut reps = 0u32;
        while t0.elapsed() < Duration::from_millis(100) {
            (case.run)();
            reps += 1;
        }
        let per_block = (reps / 5).max(1);
        // Calls slower than the warm-up get 7 blocks of one call (the full-covariance
        // mode on 3×200 takes seconds per batch).
        let blocks = if reps == 1 { 7 } else { 31 };
        let mut wall = Vec::new();
        let mut cpu = Vec::new();
        for _ in 0..blocks {
            let c0 = cpu_ns();
            let t = Instant::now();
            for _ in 0..per_block {
                (case.run)();
            }
            wall.push(t.elapsed().as_secs_f64() / per_block as f64);
            if let (Some(a), Some(b)) = (c0, cpu_ns()) {
                cpu.push((b - a) as f64 * 1e-9 / per_block as f64);
            }
        }
        wall.sort_by(f64::total_cmp);
        cpu.sort_by(f64::total_cmp);
        let wmed = wall[wall.len() / 2];
        let cmed = if cpu.is_empty() {
            wmed
        } else {
            cpu[cpu.len() / 2]
        };
        let target = if case.target_us.is_nan() {
            "-".to_string()
        } else {
            format!(
                "≤{} {}",
                case.target_us,
                if cmed * 1e6 <= case.target_us {
                    "met"
                } else {
                    "MISSED"
                }
            )
        };
        println!(
            "{:<48} {:>9.1} {:>8.1} {:>9.1} {:>8.1} {:>8.2} {:>8.2} {:>12}",
            case.name,
            wmed * 1e6,
            wall[0] * 1e6,
            cmed * 1e6,
            cpu.first().copied().unwrap_or(wmed) * 1e6,
            case.flops / 1e6,
            case.flops / cmed / 1e9,
            target
        );
    }
}

/// What the learner pays: one online `retrain()` of a stochastic NN (mean and error
/// net) at 10, 30 and 60 samples, for the pouring stages' compact dims and each preset,
/// warm started as in the learner (a retrain after every added sample; each retrain is
/// timed, the figures at N = 10, 30, 60 and the mean over all 60 are printed). Samples: a
/// smooth nonlinear map plus noise, inputs in [−1, 1]. Presets: `fast,online` by
/// default; `NN_RETRAIN_PRESETS=fast,online,adam` adds the Adam preset (~5 min).
fn retrain_group() {
    const STAGES: [(&str, usize, usize); 4] = [
        ("stage0 3→3", 3, 3),
        ("stage1 5→5", 5, 5),
        ("stage2 5→4", 5, 4),
        ("stage3 4→2", 4, 2),
    ];
    type Preset = fn(u64) -> NnConfig;
    let presets: [(&str, Preset); 3] = [
        ("fast", NnConfig::fast),
        ("online", NnConfig::online),
        ("adam", NnConfig::adam),
    ];
    let only = std::env::var("NN_RETRAIN_PRESETS").unwrap_or_else(|_| "fast,online".into());
    println!(
        "\nretrain (one OnlineModel::retrain at N samples, warm started; cpu = this thread on a CPU; updates = mean + error net):"
    );
    println!(
        "{:<8} {:<11} {:>4} {:>10} {:>10} {:>8} {:>10}",
        "preset", "stage", "N", "wall ms", "cpu ms", "updates", "µs/update"
    );
    for (pname, preset) in presets {
        if !only.split(',').any(|p| p == pname) {
            continue;
        }
        let mut sum_cpu = [0.0f64; 3];
        let (mut all_cpu, mut worst) = (0.0f64, 0.0f64);
        for (sname, i, o) in STAGES {
            let mut m = StochasticNn::new(i, o, preset(11)).unwrap();
            let mut rng = StdRng::seed_from_u64(12);
            let a = DMatrix::from_fn(o, i, |_, _| rng.random_range(-1.5..1.5));
            for n in 1..=60usize {
                let x: Vec<f64> = (0..i).map(|_| rng.random_range(-1.0..1.0)).collect();
                let y: Vec<f64> = (0..o)
                    .map(|r| {
                        let z: f64 = (0..i).map(|c| a[(r, c)] * x[c]).sum();
                        z.sin() + 0.3 * z + 0.02 * rng.random_range(-1.0..1.0)
                    })
                    .collect();
                m.add_sample(&x, &y).unwrap();
                let c0 = cpu_ns();
                let t = Instant::now();
                let rep = m.retrain().unwrap();
                let wall = t.elapsed().as_secs_f64();
                let cpu = match (c0, cpu_ns()) {
                    (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
                    _ => wall,
                };
                all_cpu += cpu;
                worst = worst.max(cpu);
                if let Some(k) = [10, 30, 60].iter().position(|&k| k == n) {
                    sum_cpu[k] += cpu;
                    let updates = rep.mean.updates + rep.error.updates;
                    println!(
                        "{:<8} {:<11} {:>4} {:>10.1} {:>10.1} {:>8} {:>10.1}",
                        pname,
                        sname,
                        n,
                        wall * 1e3,
                        cpu * 1e3,
                        updates,
                        cpu * 1e6 / updates.max(1) as f64
                    );
                }
            }
        }
        println!(
            "{pname}: cpu per retrain, mean of the 4 stages at N = 10, 30, 60: {:.1}, {:.1}, {:.1} ms; over all 4×60 retrains: mean {:.1} ms, worst {:.1} ms",
            sum_cpu[0] / 4.0 * 1e3,
            sum_cpu[1] / 4.0 * 1e3,
            sum_cpu[2] / 4.0 * 1e3,
            all_cpu / 240.0 * 1e3,
            worst * 1e3
        );
    }
}

/// The figures `benches/peers.sh` compares with the JAX peer (`benches/peers/jax_anchor.py`),
/// under the peer's names, timed as the peer times them: 10 untimed warm-up calls, then
/// the median (and minimum) wall time of `reps` single calls. The net is the peer's
/// [8, 200, 200, 200, 5], f64, one thread.
///
/// - `train_b{10,64}_f64`: one Adam (lr 1e-3) step of the MLP on squared error, no
///   dropout (the peer: optax.adam via value_and_grad, MSE).
/// - `prop_b{1,32}_f64`: the mean net alone, as the peer: mean and diagonal variance
///   layer by layer from N(μ, diag(v)), then the output covariances
///   W_L diag(v_L−1) W_Lᵀ. `propvjp_*`: the same recording a tape, then the exact VJP
///   of sum(E[y]) w.r.t. μ (through the mean and the variance paths).
/// - `*_precise`: the same with libm's erfc and std's exp instead of the default
///   vectorised approximations (erfc to ~1.2e-7 relative).
/// - `*_f32`: the same with the prediction products in f32 (`Precision::F32`).
/// - `model_*`: what the planner calls, `StochasticNn` (trained, standardised), which
///   also runs the error net at the input mean: more work than the peer's figure.
fn peers(reps: usize) {
    let mut v: Vec<(String, Box<dyn FnMut()>)> = Vec::new();
    for n in [10, 64] {
        let mut m = net(1);
        let mut rng = StdRng::seed_from_u64(2);
        let x = DMatrix::from_fn(8, n, |_, _| rng.random_range(-1.0..1.0));
        let t = DMatrix::from_fn(5, n, |_, _| rng.random_range(-1.0..1.0));
        let mut o = OptimizerState::new(OptimizerConfig::adam(1e-3), &m.param_lens());
        let mut s = TrainScratch::default();
        v.push((
            format!("train_b{n}_f64"),
            Box::new(move || {
                let batch = LossBatch {
                    x: &x,
                    t: &t,
                    loss: Loss::Squared,
                    dropout: 0.0,
                    weight_decay: 0.0,
                };
                black_box(m.train_step(batch, &mut o, &mut s, &mut rng));
            }),
        ));
    }
    let mlp = std::sync::Arc::new(net(4));
    let mut net32 = net(4);
    net32.set_prediction_precision(Precision::F32);
    let mlp32 = std::sync::Arc::new(net32);
    for (fns, tag, mlp) in [
        (SpecialFns::Fast, "_f64", &mlp),
        (SpecialFns::Precise, "_f64_precise", &mlp),
        (SpecialFns::Fast, "_f32", &mlp32),
    ] {
        for n in [1, 32] {
            let b = batch(8, n, 10 + n as u64);
            let (m, mu, cov) = (mlp.clone(), b.mean.clone(), b.cov.clone());
            v.push((
                format!("prop_b{n}{tag}"),
                Box::new(move || {
                    let p = m.propagate(&mu, &cov, fns, None);
                    black_box(m.output_covs(p.last_var.as_ref().expect("variances")));
                    black_box(p.mean);
                }),
            ));
            let (m, mu, cov) = (mlp.clone(), b.mean, b.cov);
            let g = DMatrix::from_element(5, n, 1.0);
            v.push((
                format!("propvjp_b{n}{tag}"),
                Box::new(move || {
                    let p = m.propagate(&mu, &cov, fns, Some(GradientMode::Exact));
                    black_box(m.output_covs(p.last_var.as_ref().expect("variances")));
                    black_box(m.vjp(p.tape.as_ref().expect("tape"), &g));
                    black_box(p.mean);
                }),
            ));
        }
    }
    let model = std::sync::Arc::new(trained_model());
    let mut model32 = trained_model();
    model32.set_prediction_precision(Precision::F32);
    let model32 = std::sync::Arc::new(model32);
    for n in [1, 32] {
        let (m, b) = (model32.clone(), batch(8, n, 20 + n as u64));
        let g = DMatrix::from_element(5, n, 1.0);
        v.push((
            format!("model_propvjp_b{n}_f32"),
            Box::new(move || {
                let (p, tape) = m.predict_with_tape(&b).unwrap();
                black_box(p);
                black_box(m.vjp_mean(&tape, &g).unwrap());
            }),
        ));
        let (m, b) = (model.clone(), batch(8, n, 20 + n as u64));
        v.push((
            format!("model_prop_b{n}_f64"),
            Box::new(move || drop(black_box(m.predict(&b).unwrap()))),
        ));
        let (m, b) = (model.clone(), batch(8, n, 20 + n as u64));
        let g = DMatrix::from_element(5, n, 1.0);
        v.push((
            format!("model_propvjp_b{n}_f64"),
            Box::new(move || {
                let (p, tape) = m.predict_with_tape(&b).unwrap();
                black_box(p);
                black_box(m.vjp_mean(&tape, &g).unwrap());
            }),
        ));
    }
    println!(
        "# tasklevel nn peers: median of {reps} single calls after 10 warm-up calls, wall time"
    );
    for (name, mut run) in v {
        for _ in 0..10 {
            run();
        }
        let mut t: Vec<f64> = (0..reps)
            .map(|_| {
                let t0 = Instant::now();
                run();
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(f64::total_cmp);
        println!("peer {name} {:.1} us min {:.1} us", t[t.len() / 2], t[0]);
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(500));
    targets = bench
}

fn main() {
    if let Some(reps) = peers_flags::peers_reps(1000) {
        peers(reps);
        return;
    }
    let quick = std::env::args().any(|a| a == "--summary-only");
    if !quick {
        benches();
        Criterion::default().configure_from_args().final_summary();
    }
    summary();
    let filter = std::env::var("NN_BENCH_FILTER").unwrap_or_default();
    if filter.is_empty() || filter.contains("retrain") {
        retrain_group();
    }
}
