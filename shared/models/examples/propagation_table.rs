//! Prints how far each propagation mode's predicted moments are from Monte Carlo on
//! fresh nets and learned checkpoints (README, "Propagation modes").
//!
//!     cargo run --release -p tasklevel-models --example propagation_table -- \
//!         [--samples 1000000] [--points 3] [--no-fresh] [--checkpoint FILE]...
//!
//! Without `--checkpoint` it also reads every `*.model` in tests/data/study-checkpoints.
//! Input N(μ, Σ): μ a training input of the model (fresh nets: their 20 N(0, I)
//! inputs), Σ = diag((scale · sd_j)²) with sd_j the spread of the training inputs.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::DMatrix;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use tasklevel_models::monte_carlo::{
    McMoments, fresh_nn, mean_error_in_sd, monte_carlo, rel_frobenius, spread,
};
use tasklevel_models::{ErrorTerm, OnlineModel, PropagationMode, StochasticModel, StochasticNn};

const SCALES: [f64; 4] = [0.01, 0.03, 0.1, 0.3];

struct Args {
    samples: usize,
    points: usize,
    fresh: bool,
    checkpoints: Vec<PathBuf>,
}

fn args() -> Args {
    let mut a = Args {
        samples: 1_000_000,
        points: 3,
        fresh: true,
        checkpoints: Vec::new(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(s) = it.next() {
        match s.as_str() {
            "--samples" => a.samples = it.next().and_then(|v| v.parse().ok()).expect("N"),
            "--points" => a.points = it.next().and_then(|v| v.parse().ok()).expect("K"),
            "--no-fresh" => a.fresh = false,
            "--checkpoint" => a.checkpoints.push(it.next().expect("FILE").into()),
            other => panic!("unknown argument {other}"),
        }
    }
    if a.checkpoints.is_empty() {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/study-checkpoints");
        if let Ok(rd) = std::fs::read_dir(&dir) {
            let mut v: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "model"))
                .collect();
            v.sort();
            a.checkpoints = v;
        }
    }
    a
}

/// One model to measure: a name, the model, its training inputs.
struct Subject {
    name: String,
    nn: StochasticNn,
    data: DMatrix<f64>,
}

fn subjects(a: &Args) -> Vec<Subject> {
    let mut v = Vec::new();
    if a.fresh {
        for hidden in [&[64][..], &[64, 64, 64], &[200, 200, 200]] {
            let (nn, data) = fresh_nn(5, 4, hidden, 7).unwrap();
            let shape = format!("{}×{}", hidden.len(), hidden[0]);
            v.push(Subject {
                name: format!("fresh {shape} 5→4"),
                nn,
                data,
            });
        }
    }
    for p in &a.checkpoints {
        let nn = StochasticNn::load(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let (x, _) = nn.samples();
        let h = &nn.config().hidden;
        let name = format!(
            "{} ({}×{} {}→{}, {} samples)",
            p.file_stem().unwrap_or_default().to_string_lossy(),
            h.len(),
            h[0],
            nn.input_dim(),
            nn.output_dim(),
            nn.num_samples()
        );
        v.push(Subject { name, nn, data: x });
    }
    v
}

/// Errors of one mode at one point: mean (in MC sd), mean-net covariance, total
/// covariance with each error term, per-output variance ratios.
#[derive(Default, Clone)]
struct Errors {
    mean: Vec<f64>,
    cov: Vec<f64>,
    total: [Vec<f64>; 2],
    ratio: Vec<f64>,
}

fn measure(
    nn: &mut StochasticNn,
    mu: &[f64],
    sigma: &DMatrix<f64>,
    mc: &McMoments,
    e: &mut Errors,
) {
    for (t, term) in ErrorTerm::ALL.into_iter().enumerate() {
        nn.set_error_term(term);
        let (m, c) = nn.predict_one(mu, Some(sigma)).unwrap();
        e.total[t].push(rel_frobenius(&c, &mc.cov_total()));
        if term == ErrorTerm::AtMean {
            let mean_net = c - DMatrix::from_diagonal(&mc.err_sq_at_mean);
            e.cov.push(rel_frobenius(&mean_net, &mc.cov_mean_net));
            e.mean.push(mean_error_in_sd(&m, mc));
            for j in 0..mu.len().min(mean_net.nrows()) {
                e.ratio.push(mean_net[(j, j)] / mc.cov_mean_net[(j, j)]);
            }
        }
    }
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::max)
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::min)
}

type Row = (String, f64, Vec<Errors>);

fn rows(a: &Args) -> Vec<Row> {
    let mut out = Vec::new();
    for mut s in subjects(a) {
        let sd = spread(&s.data);
        let mut rng = StdRng::seed_from_u64(3);
        let points: Vec<usize> = (0..a.points)
            .map(|_| rng.random_range(0..s.data.ncols()))
            .collect();
        for scale in SCALES {
            let sigma = DMatrix::from_diagonal(&sd.map(|x| (x * scale).powi(2)));
            let mut errs = vec![Errors::default(); PropagationMode::ALL.len()];
            for (k, &p) in points.iter().enumerate() {
                let mu: Vec<f64> = s.data.column(p).iter().copied().collect();
                let mc = monte_carlo(&s.nn, &mu, &sigma, a.samples, 100 + k as u64).unwrap();
                for (m, mode) in PropagationMode::ALL.into_iter().enumerate() {
                    s.nn.set_propagation(mode);
                    measure(&mut s.nn, &mu, &sigma, &mc, &mut errs[m]);
                }
            }
            eprintln!("{} at {scale}: done", s.name);
            out.push((s.name.clone(), scale, errs));
        }
    }
    out
}

fn print_table(title: &str, rows: &[Row], cell: impl Fn(&Errors) -> String) {
    println!("\n{title}\n");
    let modes: Vec<&str> = PropagationMode::ALL.iter().map(|m| m.name()).collect();
    println!("| model | input sd | {} |", modes.join(" | "));
    println!("|---|---|{}", "---|".repeat(modes.len()));
    for (name, scale, errs) in rows {
        let cells: Vec<String> = errs.iter().map(&cell).collect();
        println!(
            "| {name} | {:.0} % | {} |",
            scale * 100.0,
            cells.join(" | ")
        );
    }
}

fn main() {
    let a = args();
    let rows = rows(&a);
    println!(
        "Monte Carlo: {} input samples per point, {} points (training inputs) per row; \
         MC noise of a covariance ≈ {:.1e} relative.",
        a.samples,
        a.points,
        (2.0 / a.samples as f64).sqrt()
    );
    print_table(
        "Mean net's covariance: ‖P − Cov_MC[F(x)]‖_F / ‖Cov_MC[F(x)]‖_F, median [max] over points",
        &rows,
        |e| format!("{:.3} [{:.3}]", median(&e.cov), max(&e.cov)),
    );
    print_table(
        "Per-output variance, predicted / MC: [min, max] over outputs and points",
        &rows,
        |e| format!("{:.2}–{:.2}", min(&e.ratio), max(&e.ratio)),
    );
    print_table(
        "Mean: ‖E_P[y] − E_MC[F(x)]‖ / √tr Cov_MC[F(x)], max over points",
        &rows,
        |e| format!("{:.3}", max(&e.mean)),
    );
    print_table(
        "Total covariance vs MC of F(x) + ΔF(x)·η, median over points: error term at_mean / expected",
        &rows,
        |e| format!("{:.3} / {:.3}", median(&e.total[0]), median(&e.total[1])),
    );
}
