//! Tests of the propagation modes: every reverse pass against central finite
//! differences, the deterministic limit, and accuracy against Monte Carlo.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::monte_carlo::{mean_error_in_sd, monte_carlo, rel_frobenius};
use crate::propagation::OutputAdjoint;
use crate::special::SpecialFns;
use crate::tests::{committee_config, rand_cov, randn, rel_err, trained_near_linear, trained_nn};
use crate::{
    BatchCov, ErrorTerm, GaussianBatch, ModelError, PropagationMode, StochasticModel, StochasticNn,
};
use nalgebra::DMatrix;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Per input i: gᵢᵀE[yᵢ] + ⟨Gᵢ, Cov[yᵢ]⟩.
fn objective(
    nn: &StochasticNn,
    mu: &DMatrix<f64>,
    cov: &BatchCov,
    g: &DMatrix<f64>,
    gs: &[DMatrix<f64>],
) -> Vec<f64> {
    let p = nn
        .predict(&GaussianBatch {
            mean: mu.clone(),
            cov: cov.clone(),
        })
        .unwrap();
    (0..mu.ncols())
        .map(|i| p.mean.column(i).dot(&g.column(i)) + p.cov[i].component_mul(&gs[i]).sum())
        .collect()
}

/// Central differences of [`objective`] w.r.t. each input mean.
fn fd_mean(
    nn: &StochasticNn,
    mu: &DMatrix<f64>,
    cov: &BatchCov,
    g: &DMatrix<f64>,
    gs: &[DMatrix<f64>],
    h: f64,
) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(mu.nrows(), mu.ncols());
    for j in 0..mu.nrows() {
        let (mut p, mut q) = (mu.clone(), mu.clone());
        p.row_mut(j).add_scalar_mut(h);
        q.row_mut(j).add_scalar_mut(-h);
        let (fp, fq) = (objective(nn, &p, cov, g, gs), objective(nn, &q, cov, g, gs));
        for i in 0..mu.ncols() {
            out[(j, i)] = (fp[i] - fq[i]) / (2.0 * h);
        }
    }
    out
}

/// Central differences of [`objective`] w.r.t. each entry of each full input
/// covariance (Σ_jk and Σ_kj moved together, the derivative shared between them).
fn fd_cov(
    nn: &StochasticNn,
    mu: &DMatrix<f64>,
    sigma: &[DMatrix<f64>],
    g: &DMatrix<f64>,
    gs: &[DMatrix<f64>],
    h: f64,
) -> Vec<DMatrix<f64>> {
    let d = mu.nrows();
    let mut out = vec![DMatrix::zeros(d, d); mu.ncols()];
    for j in 0..d {
        for k in 0..=j {
            let moved = |sign: f64| {
                let list = sigma
                    .iter()
                    .map(|s| {
                        let mut s = s.clone();
                        s[(j, k)] += sign * h;
                        if j != k {
                            s[(k, j)] += sign * h;
                        }
                        s
                    })
                    .collect();
                objective(nn, mu, &BatchCov::Full(list), g, gs)
            };
            let (fp, fq) = (moved(1.0), moved(-1.0));
            for (i, o) in out.iter_mut().enumerate() {
                let dv = (fp[i] - fq[i]) / (2.0 * h);
                let share = if j == k { dv } else { dv / 2.0 };
                o[(j, k)] = share;
                o[(k, j)] = share;
            }
        }
    }
    out
}

fn with_mode(seed: u64, mode: PropagationMode, term: ErrorTerm) -> StochasticNn {
    let mut nn = trained_nn(seed, SpecialFns::Precise);
    nn.set_propagation(mode);
    nn.set_error_term(term);
    nn
}

/// Predicts with a tape and returns the moment adjoints for (g, gs).
fn adjoints(
    nn: &StochasticNn,
    mu: &DMatrix<f64>,
    cov: &BatchCov,
    g: &DMatrix<f64>,
    gs: &[DMatrix<f64>],
) -> (crate::InputAdjoint, crate::ModelTape) {
    let batch = GaussianBatch {
        mean: mu.clone(),
        cov: cov.clone(),
    };
    let (_, tape) = nn.predict_with_tape(&batch).unwrap();
    (
        nn.vjp_moments(&tape, OutputAdjoint::of_moments(g, gs))
            .unwrap(),
        tape,
    )
}

fn max_rel(a: &[DMatrix<f64>], b: &[DMatrix<f64>]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| rel_err(x, y))
        .fold(0.0, f64::max)
}

#[test]
fn every_mode_s_reverse_pass_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(41);
    let n = 4;
    let mu = DMatrix::from_fn(3, n, |_, _| rng.random_range(-1.0..3.0));
    let g = randn(&mut rng, 2, n);
    let gs: Vec<DMatrix<f64>> = (0..n).map(|_| randn(&mut rng, 2, 2)).collect();
    let sigma: Vec<DMatrix<f64>> = (0..n).map(|_| rand_cov(&mut rng, 3, 0.3)).collect();
    let var = DMatrix::from_fn(3, n, |_, _| rng.random_range(0.02..0.5));
    for mode in PropagationMode::ALL {
        for term in ErrorTerm::ALL {
            let nn = with_mode(3, mode, term);
            let full = BatchCov::Full(sigma.clone());
            let (adj, tape) = adjoints(&nn, &mu, &full, &g, &gs);
            let e_mean = rel_err(&adj.mean, &fd_mean(&nn, &mu, &full, &g, &gs, 1e-5));
            let e_cov = max_rel(&adj.cov, &fd_cov(&nn, &mu, &sigma, &g, &gs, 1e-5));
            // Mean only: vjp_mean, and the Σ adjoint of gᵀE[y] alone.
            let zero = vec![DMatrix::zeros(2, 2); n];
            let only = nn.vjp_moments(&tape, OutputAdjoint::of_mean(&g)).unwrap();
            let e_only = rel_err(&nn.vjp_mean(&tape, &g).unwrap(), &only.mean).max(rel_err(
                &only.mean,
                &fd_mean(&nn, &mu, &full, &g, &zero, 1e-5),
            ));
            let fd_only = fd_cov(&nn, &mu, &sigma, &g, &zero, 1e-5);
            // The linearisation's mean does not depend on Σ at all.
            let e_only_cov = if mode == PropagationMode::Linearized {
                only.cov.iter().map(|c| c.amax()).fold(0.0, f64::max)
            } else {
                max_rel(&only.cov, &fd_only)
            };
            println!(
                "{mode} / {term}: ∂/∂μ {e_mean:.1e}, ∂/∂Σ {e_cov:.1e}, mean only {e_only:.1e} / {e_only_cov:.1e}"
            );
            for (what, e) in [
                ("mean", e_mean),
                ("cov", e_cov),
                ("mean only", e_only),
                ("mean only ∂/∂Σ", e_only_cov),
            ] {
                assert!(e < 1e-5, "{mode} / {term} {what}: relative error {e:e}");
            }
            // Diagonal input covariances: the adjoint's diagonal is ∂f/∂variances.
            let diag = BatchCov::Diagonal(var.clone());
            let (adj, _) = adjoints(&nn, &mu, &diag, &g, &gs);
            let as_full: Vec<DMatrix<f64>> = var
                .column_iter()
                .map(|c| DMatrix::from_diagonal(&c.into_owned()))
                .collect();
            let fd = fd_cov(&nn, &mu, &as_full, &g, &gs, 1e-5);
            let diag_of = |m: &DMatrix<f64>| DMatrix::from_fn(3, 1, |j, _| m[(j, j)]);
            for (i, (a, f)) in adj.cov.iter().zip(&fd).enumerate() {
                let e = rel_err(&diag_of(a), &diag_of(f));
                assert!(e < 1e-5, "{mode} / {term} diagonal input {i}: {e:e}");
            }
            let e = rel_err(&adj.mean, &fd_mean(&nn, &mu, &diag, &g, &gs, 1e-5));
            assert!(e < 1e-5, "{mode} / {term} diagonal input mean: {e:e}");
        }
    }
}

#[test]
fn reverse_passes_with_the_fast_special_functions_stay_close_to_finite_differences() {
    // As for the diagonal mode (tests::vjp_with_fast_erfc_is_close_to_finite_differences):
    // the 1.2e-7 erfc makes the moments a slightly different function.
    let mut rng = StdRng::seed_from_u64(43);
    let mu = DMatrix::from_fn(3, 3, |_, _| rng.random_range(-1.0..3.0));
    let g = randn(&mut rng, 2, 3);
    let gs: Vec<DMatrix<f64>> = (0..3).map(|_| randn(&mut rng, 2, 2)).collect();
    let cov = BatchCov::Full((0..3).map(|_| rand_cov(&mut rng, 3, 0.3)).collect());
    for mode in PropagationMode::ALL {
        let mut nn = trained_nn(6, SpecialFns::Fast);
        nn.set_propagation(mode);
        let (adj, _) = adjoints(&nn, &mu, &cov, &g, &gs);
        let e = rel_err(&adj.mean, &fd_mean(&nn, &mu, &cov, &g, &gs, 1e-4));
        println!("{mode}, fast erfc: ∂/∂μ relative error {e:.1e}");
        assert!(e < 2e-5, "{mode}: {e:e}");
    }
}

#[test]
fn deterministic_inputs_give_the_same_prediction_in_every_mode() {
    let mut rng = StdRng::seed_from_u64(42);
    let mu = DMatrix::from_fn(3, 5, |_, _| rng.random_range(-1.0..3.0));
    let batch = GaussianBatch::deterministic(mu.clone());
    let reference = with_mode(4, PropagationMode::Diagonal, ErrorTerm::AtMean)
        .predict(&batch)
        .unwrap();
    let g = randn(&mut rng, 2, 5);
    let gs: Vec<DMatrix<f64>> = (0..5).map(|_| randn(&mut rng, 2, 2)).collect();
    for term in ErrorTerm::ALL {
        let lin = with_mode(4, PropagationMode::Linearized, term);
        let (_, t) = lin.predict_with_tape(&batch).unwrap();
        let lin_adj = lin
            .vjp_moments(&t, OutputAdjoint::of_moments(&g, &gs))
            .unwrap();
        for mode in PropagationMode::ALL {
            let nn = with_mode(4, mode, term);
            let p = nn.predict(&batch).unwrap();
            assert!(rel_err(&p.mean, &reference.mean) < 1e-12, "{mode} / {term}");
            assert!(max_rel(&p.cov, &reference.cov) < 1e-12, "{mode} / {term}");
            // Every mode that is exact to first order in Σ has the linearisation's
            // covariance adjoint Jᵀ G J at Σ = 0; the diagonal one does not.
            let (_, t) = nn.predict_with_tape(&batch).unwrap();
            let adj = nn
                .vjp_moments(&t, OutputAdjoint::of_moments(&g, &gs))
                .unwrap();
            let e = max_rel(&adj.cov, &lin_adj.cov);
            if mode == PropagationMode::Diagonal {
                assert!(e > 1e-3, "{mode} / {term}: {e:e}");
            } else {
                assert!(e < 1e-10, "{mode} / {term}: {e:e}");
            }
        }
    }
}

#[test]
fn unsupported_moment_gradients_are_errors() {
    let mut nn = trained_nn(5, SpecialFns::Fast);
    nn.set_gradient_mode(crate::GradientMode::MeanPathOnly);
    let batch = GaussianBatch {
        mean: DMatrix::from_element(3, 1, 0.5),
        cov: BatchCov::Diagonal(DMatrix::from_element(3, 1, 0.1)),
    };
    let (_, t) = nn.predict_with_tape(&batch).unwrap();
    let g = DMatrix::from_element(2, 1, 1.0);
    assert!(matches!(
        nn.vjp_moments(&t, OutputAdjoint::of_mean(&g)),
        Err(ModelError::Unsupported(_))
    ));
    let mut lwr = crate::Lwr::new(3, 2, crate::LwrConfig::default()).unwrap();
    for i in 0..10 {
        let x = i as f64 / 10.0;
        crate::OnlineModel::add_sample(&mut lwr, &[x, 1.0 - x, x * x], &[x, 2.0 * x]).unwrap();
    }
    crate::OnlineModel::retrain(&mut lwr).unwrap();
    let (_, t) = lwr.predict_with_tape(&batch).unwrap();
    assert!(matches!(
        lwr.vjp_moments(&t, OutputAdjoint::of_mean(&g)),
        Err(ModelError::Unsupported(_))
    ));
    // A wrongly shaped covariance gradient is a dimension error.
    nn.set_gradient_mode(crate::GradientMode::Exact);
    let (_, t) = nn.predict_with_tape(&batch).unwrap();
    let bad = vec![DMatrix::zeros(3, 3)];
    assert!(matches!(
        nn.vjp_moments(&t, OutputAdjoint::of_moments(&g, &bad)),
        Err(ModelError::Dimension { .. })
    ));
}

/// The CI part of the accuracy table (README, "Propagation modes"): fresh nets, 2·10⁵
/// samples, bounds with a margin over what the table's 10⁶-sample runs measured.
#[test]
fn modes_are_as_accurate_as_the_table_says() {
    let cases: [(&[usize], f64, [f64; 4]); 4] = [
        // hidden, input sd (× data spread), largest cov error: diagonal, linearized,
        // low rank, full
        (&[64], 0.01, [3.0, 0.02, 0.02, 0.02]),
        (&[64], 0.3, [3.0, 0.4, 0.03, 0.02]),
        (&[64, 64, 64], 0.01, [3.0, 0.02, 0.02, 0.02]),
        (&[64, 64, 64], 0.3, [3.0, 0.5, 0.06, 0.05]),
    ];
    for (hidden, scale, bounds) in cases {
        let (mut nn, data) = crate::monte_carlo::fresh_nn(5, 4, hidden, 7).unwrap();
        let mu: Vec<f64> = data.column(0).iter().copied().collect();
        let sd = crate::monte_carlo::spread(&data);
        let sigma = DMatrix::from_diagonal(&sd.map(|s| (s * scale).powi(2)));
        let mc = monte_carlo(&nn, &mu, &sigma, 200_000, 11).unwrap();
        for (mode, bound) in PropagationMode::ALL.into_iter().zip(bounds) {
            nn.set_propagation(mode);
            let (m, c) = nn.predict_one(&mu, Some(&sigma)).unwrap();
            let e = rel_frobenius(
                &(c - DMatrix::from_diagonal(&mc.err_sq_at_mean)),
                &mc.cov_mean_net,
            );
            let em = mean_error_in_sd(&m, &mc);
            println!("{hidden:?} scale {scale}: {mode}: cov {e:.3}, mean {em:.3} sd");
            assert!(e < bound, "{hidden:?} scale {scale} {mode}: cov error {e}");
            assert!(
                em < 0.5,
                "{hidden:?} scale {scale} {mode}: mean error {em} sd"
            );
        }
    }
}

/// The learned checkpoints of tests/data/study-checkpoints (README there).
fn checkpoints() -> Vec<(String, StochasticNn)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/study-checkpoints");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "model"))
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let name = p.file_stem().unwrap().to_string_lossy().into_owned();
            (name, StochasticNn::load(&p).unwrap())
        })
        .collect()
}

/// The CI part of the table's checkpoint rows: one training input per checkpoint, 10⁵
/// samples, input sd 1 % and 10 % of the data spread.
#[test]
fn modes_on_learned_checkpoints_are_as_accurate_as_the_table_says() {
    let cps = checkpoints();
    assert!(cps.len() >= 3, "fixtures missing");
    for (name, mut nn) in cps {
        assert_eq!(crate::OnlineModel::num_samples(&nn), 60, "{name}");
        let (x, _) = nn.samples();
        let mu: Vec<f64> = x.column(5).iter().copied().collect();
        let sd = crate::monte_carlo::spread(&x);
        for scale in [0.01, 0.1] {
            let sigma = DMatrix::from_diagonal(&sd.map(|s| (s * scale).powi(2)));
            let mc = monte_carlo(&nn, &mu, &sigma, 100_000, 12).unwrap();
            for mode in PropagationMode::ALL {
                nn.set_propagation(mode);
                let (m, c) = nn.predict_one(&mu, Some(&sigma)).unwrap();
                let c = c - DMatrix::from_diagonal(&mc.err_sq_at_mean);
                let e = rel_frobenius(&c, &mc.cov_mean_net);
                let em = mean_error_in_sd(&m, &mc);
                println!("{name} scale {scale}: {mode}: cov {e:.3}, mean {em:.3} sd");
                let (cov_bound, mean_bound) = checkpoint_bounds(&nn, mode, scale);
                if std::env::var_os("CHECKPOINT_TABLE").is_some() {
                    continue;
                }
                assert!(e < cov_bound, "{name} scale {scale} {mode}: cov error {e}");
                assert!(
                    em < mean_bound,
                    "{name} scale {scale} {mode}: mean error {em}"
                );
            }
        }
    }
}

/// Largest (covariance, mean) errors the checkpoint test accepts, with a margin over
/// what it measures. The 3×200 net has ReLU kinks within 1 % of the data spread of its
/// inputs: at 10 % no mode is accurate there (README), only sanity is checked.
fn checkpoint_bounds(nn: &StochasticNn, mode: PropagationMode, scale: f64) -> (f64, f64) {
    let deep = nn.config().hidden.len() > 2;
    match (mode, scale < 0.05, deep) {
        (PropagationMode::Diagonal, _, _) => (1.5, 1.5),
        (PropagationMode::Linearized, true, _) => (0.6, 0.2),
        // 0.68 on the 2×32 flow-control checkpoint of 2026-12-24.
        (PropagationMode::Linearized, false, _) => (0.8, 1.5),
        (PropagationMode::LowRank, true, _) => (0.03, 0.02),
        (PropagationMode::FullCovariance, true, _) => (0.08, 0.02),
        (_, false, false) => (0.15, 0.05),
        (_, false, true) => (10.0, 0.5),
    }
}

#[test]
fn the_disagreement_term_s_reverse_pass_matches_finite_differences() {
    // Inputs partly outside the samples' box, where the fold nets disagree most.
    let (base, _) = trained_near_linear(committee_config(8, 1.0), 30, -1.0..1.0);
    let mut rng = StdRng::seed_from_u64(47);
    let n = 3;
    let mu = DMatrix::from_fn(3, n, |_, _| rng.random_range(-2.0..2.0));
    let g = randn(&mut rng, 2, n);
    let gs: Vec<DMatrix<f64>> = (0..n).map(|_| randn(&mut rng, 2, 2)).collect();
    let sigma: Vec<DMatrix<f64>> = (0..n).map(|_| rand_cov(&mut rng, 3, 0.3)).collect();
    let full = BatchCov::Full(sigma.clone());
    for mode in PropagationMode::ALL {
        for term in ErrorTerm::ALL {
            let mut nn = base.clone();
            nn.set_propagation(mode);
            nn.set_error_term(term);
            let (adj, _) = adjoints(&nn, &mu, &full, &g, &gs);
            let e_mean = rel_err(&adj.mean, &fd_mean(&nn, &mu, &full, &g, &gs, 1e-5));
            let e_cov = max_rel(&adj.cov, &fd_cov(&nn, &mu, &sigma, &g, &gs, 1e-5));
            println!("{mode} / {term} with disagreement: ∂/∂μ {e_mean:.1e}, ∂/∂Σ {e_cov:.1e}");
            assert!(
                e_mean < 1e-5,
                "{mode} / {term}: ∂/∂μ relative error {e_mean:e}"
            );
            assert!(
                e_cov < 1e-5,
                "{mode} / {term}: ∂/∂Σ relative error {e_cov:e}"
            );
        }
    }
}
