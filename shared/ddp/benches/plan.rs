//! Planner benchmark: a chain of four stochastic NNs [in, 200, 200, 200, out] with the
//! pouring dimensions (2, 3, 5, 4, 2), actions at stages 0 (1-d) and 1 (2-d), and the
//! quadratic end reward −100 (0.5 − x4₀)² − x4₁².
//!
//! - `fixed_work`: 16 starts × 50 iterations (no early stop, no screening, no
//!   finite-difference phase); prints its FLOP count and achieved GFLOP/s.
//! - `default`: the default planner configuration, run to its own stopping rules.
//! - `time_to_quality`: the default configuration capped at the fewest iterations
//!   whose plan is within 1% of the 21×21×21 grid optimum
//!   ((J_grid − J)/|J_grid| ≤ 0.01, right for negative returns).
//!
//! `-- --peers [--reps N]` times only the figures `benches/peers.sh` sets beside the
//! JAX peer (16 starts × 50 iterations, Adam steps as the peer's, one and two
//! threads, and the quasi-Newton fixed work above), one `peer` line each.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../../../benches/peers_flags.rs"]
mod peers_flags;

#[path = "../tests/common/mod.rs"]
mod common;

use common::*;
use criterion::{Criterion, criterion_group};
use std::hint::black_box;
use std::time::{Duration, Instant};
use tasklevel_ddp::*;
use tasklevel_models::Precision;

const X0: [f64; 2] = [0.2, -0.4];

/// Multiply-adds per plan column of one batched forward pass with tape plus the
/// backward pass, counting the matrix products only (mean path, variance path where
/// the stage input is uncertain, error net at the mean, output covariances, and the
/// transposed products of the vector-Jacobian product); FLOPs are twice this.
fn macs_per_column(sizes: &[Vec<usize>], with_backward: bool) -> f64 {
    let mut total = 0.0;
    for (n, s) in sizes.iter().enumerate() {
        let layers: Vec<f64> = s.windows(2).map(|w| (w[0] * w[1]) as f64).collect();
        let mean: f64 = layers.iter().sum();
        let hidden_to_hidden: f64 = layers[1..layers.len() - 1].iter().sum();
        let uncertain = n > 0;
        let out = s[s.len() - 1] as f64;
        let last_hidden = s[s.len() - 2] as f64;
        let mut f = 2.0 * mean; // mean net + error net at the mean
        if uncertain {
            f += layers[0] + hidden_to_hidden + last_hidden * out * (out + 1.0) / 2.0;
        }
        if with_backward {
            f += mean;
            if uncertain {
                f += hidden_to_hidden;
            }
        }
        total += f;
    }
    total
}

/// On-CPU time of the calling thread (from /proc/thread-self/schedstat, ns), so that
/// results can be read beside wall time on a shared machine.
fn thread_cpu() -> Option<Duration> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = s.split_whitespace().next()?.parse().ok()?;
    Some(Duration::from_nanos(ns))
}

/// Median wall time and median on-CPU time of `reps` runs.
fn median_time(mut f: impl FnMut(), reps: usize) -> (Duration, Option<Duration>) {
    let mut wall = Vec::with_capacity(reps);
    let mut cpu = Vec::with_capacity(reps);
    for _ in 0..reps {
        let c0 = thread_cpu();
        let s = Instant::now();
        f();
        wall.push(s.elapsed());
        if let (Some(a), Some(b)) = (c0, thread_cpu()) {
            cpu.push(b.saturating_sub(a));
        }
    }
    wall.sort();
    cpu.sort();
    (wall[reps / 2], cpu.get(cpu.len() / 2).copied())
}

fn ms(d: Option<Duration>) -> String {
    d.map_or("n/a".into(), |d| format!("{:.1} ms", d.as_secs_f64() * 1e3))
}

/// Layer sizes of the four stage nets (3×200 hidden).
fn layer_sizes() -> Vec<Vec<usize>> {
    (0..4)
        .map(|n| {
            let mut s = vec![DIMS[n] + ACTION_DIMS[n]];
            s.extend([200, 200, 200]);
            s.push(DIMS[n + 1]);
            s
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let chain = nn_chain(1, &[200, 200, 200], 40, 300, false);
    let sizes = layer_sizes();

    let t = Instant::now();
    let grid = GridSearch::new(21)
        .plan(&chain, 0, &X0, EvalConfig::default(), &[])
        .unwrap();
    println!(
        "grid 21^3: J {:.6} at a0 {:.3?} a1 {:.3?} ({} plans, {:.2?})",
        grid.value,
        grid.action(0).unwrap().as_slice(),
        grid.action(1).unwrap().as_slice(),
        grid.stats.evaluations,
        t.elapsed()
    );

    // Fixed work.
    let fixed = DdpPlanner::new(DdpConfig::default().fixed_work(16, 50));
    let p = fixed.plan(&chain, 0, &X0, &[]).unwrap();
    assert_eq!(p.stats.iterations, 50);
    let grad_cols = (p.stats.evaluations - 1) as f64; // the last one is forward only
    let flops = 2.0 * (grad_cols * macs_per_column(&sizes, true) + macs_per_column(&sizes, false));
    let (med, cpu) = median_time(
        || {
            black_box(fixed.plan(&chain, 0, &X0, &[]).unwrap());
        },
        11,
    );
    let best = cpu.unwrap_or(med).min(med);
    println!(
        "fixed work 16 starts x 50 iterations: {} plan columns, {:.3} GFLOP (matrix products), \
         median wall {:.1} ms, on-CPU {} -> {:.1} GFLOP/s (wall), {:.1} GFLOP/s (on-CPU); J {:.6} (gap to grid {:.2e})",
        p.stats.evaluations,
        flops * 1e-9,
        med.as_secs_f64() * 1e3,
        ms(cpu),
        flops * 1e-9 / med.as_secs_f64(),
        flops * 1e-9 / best.as_secs_f64(),
        p.value,
        relative_gap(p.value, grid.value)
    );

    // The same with batches split over two threads.
    let mut cfg2 = DdpConfig::default().fixed_work(16, 50);
    cfg2.eval.threads = 2;
    let fixed2 = DdpPlanner::new(cfg2);
    let (med2, cpu2) = median_time(
        || {
            black_box(fixed2.plan(&chain, 0, &X0, &[]).unwrap());
        },
        11,
    );
    println!(
        "fixed work, 2 threads: median wall {:.1} ms ({:.1} GFLOP/s), main-thread on-CPU {}",
        med2.as_secs_f64() * 1e3,
        flops * 1e-9 / med2.as_secs_f64(),
        ms(cpu2)
    );

    // Default configuration and time to quality.
    let default = DdpPlanner::default();
    let d = default.plan(&chain, 0, &X0, &[]).unwrap();
    println!(
        "default config: J {:.6} (gap {:.2e}), {} iterations, {} plan columns, {} starts",
        d.value,
        relative_gap(d.value, grid.value),
        d.stats.iterations,
        d.stats.evaluations,
        d.stats.starts
    );
    let mut cap = 0;
    let ttq = loop {
        let cfg = DdpConfig {
            max_iterations: cap,
            ..DdpConfig::default()
        };
        let q = DdpPlanner::new(cfg.clone())
            .plan(&chain, 0, &X0, &[])
            .unwrap();
        if relative_gap(q.value, grid.value) <= 0.01 || cap >= 100 {
            println!(
                "time to quality: {cap} iterations reach J {:.6} (gap {:.2e}), {} plan columns",
                q.value,
                relative_gap(q.value, grid.value),
                q.stats.evaluations
            );
            break DdpPlanner::new(cfg);
        }
        cap += 1;
    };
    let (med, cpu) = median_time(
        || {
            black_box(ttq.plan(&chain, 0, &X0, &[]).unwrap());
        },
        11,
    );
    println!(
        "time to quality (median of 11): wall {:.1} ms, on-CPU {}",
        med.as_secs_f64() * 1e3,
        ms(cpu)
    );
    let (med, cpu) = median_time(
        || {
            black_box(default.plan(&chain, 0, &X0, &[]).unwrap());
        },
        5,
    );
    println!(
        "default config to its own stop (median of 5): wall {:.1} ms, on-CPU {}",
        med.as_secs_f64() * 1e3,
        ms(cpu)
    );

    let mut g = c.benchmark_group("plan");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(3));
    g.bench_function("fixed_work_16x50", |b| {
        b.iter(|| black_box(fixed.plan(&chain, 0, &X0, &[]).unwrap()))
    });
    g.bench_function("time_to_quality", |b| {
        b.iter(|| black_box(ttq.plan(&chain, 0, &X0, &[]).unwrap()))
    });
    g.bench_function("default", |b| {
        b.iter(|| black_box(default.plan(&chain, 0, &X0, &[]).unwrap()))
    });
    g.finish();
}

/// The figures `benches/peers.sh` compares with the JAX peer's `plan_k16_i50_f64`
/// (`benches/peers/jax_anchor.py`: 16 starts × 50 iterations of projected Adam on the
/// same 4-stage chain of [in, 200, 200, 200, out] nets), timed as the peer times them:
/// after untimed warm-up plans, the median (and minimum) wall time of `reps` plans.
///
/// - `plan_k16_i50_f64`: fixed work 16 × 50 with Adam steps (`StepRule::adam`), one
///   thread; `_t2`: the same with the batches split over two threads;
/// - `plan_k16_i50_f64_qn`: the default quasi-Newton steps with backtracking (the
///   fixed-work figure of the benchmark above), one thread;
/// - `plan_k16_i50_f32` (and `_t2`): the Adam plan over the same models predicting
///   with f32 products (`Precision::F32`).
///
/// Every iteration is one batched forward pass with tape and one backward pass over
/// the 16 starts in all three. Unlike the peer's, each stage model also runs its error
/// net at the mean (share printed), and the backward pass follows the means between
/// stages only (the peer differentiates the stage covariances as well).
fn peers(reps: usize) {
    let t = Instant::now();
    let chain = nn_chain(1, &[200, 200, 200], 40, 300, false);
    let sizes = layer_sizes();
    let err_macs: f64 = sizes
        .iter()
        .map(|s| s.windows(2).map(|w| (w[0] * w[1]) as f64).sum::<f64>())
        .sum();
    println!(
        "# tasklevel plan peers: chain of 4 trained stochastic NNs built in {:.1?}; median of \
         {reps} plans after 2 warm-up plans, wall time; error net at the mean: {:.0}% of the \
         matrix-product MACs of a column with backward pass",
        t.elapsed(),
        100.0 * err_macs / macs_per_column(&sizes, true)
    );
    let adam = DdpConfig {
        step: StepRule::adam(),
        ..DdpConfig::default()
    }
    .fixed_work(16, 50);
    let mut adam2 = adam.clone();
    adam2.eval.threads = 2;
    let qn = DdpConfig::default().fixed_work(16, 50);
    let chain32 = nn_chain_in(1, &[200, 200, 200], 40, 300, false, Precision::F32);
    for (name, cfg, chain) in [
        ("plan_k16_i50_f64", adam.clone(), &chain),
        ("plan_k16_i50_f64_t2", adam2.clone(), &chain),
        ("plan_k16_i50_f64_qn", qn, &chain),
        ("plan_k16_i50_f32", adam, &chain32),
        ("plan_k16_i50_f32_t2", adam2, &chain32),
    ] {
        let threads = cfg.eval.threads;
        let planner = DdpPlanner::new(cfg);
        let p = planner.plan(chain, 0, &X0, &[]).unwrap();
        assert_eq!(p.stats.iterations, 50);
        black_box(planner.plan(chain, 0, &X0, &[]).unwrap());
        let mut t: Vec<f64> = (0..reps)
            .map(|_| {
                let t0 = Instant::now();
                black_box(planner.plan(chain, 0, &X0, &[]).unwrap());
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(f64::total_cmp);
        println!(
            "peer {name} {:.1} us min {:.1} us threads {threads} columns {} batches {} J {:.6}",
            t[t.len() / 2],
            t[0],
            p.stats.evaluations,
            p.stats.batches,
            p.value
        );
    }
}

criterion_group!(benches, bench);

fn main() {
    if let Some(reps) = peers_flags::peers_reps(50) {
        peers(reps);
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
