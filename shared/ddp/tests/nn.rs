//! Planning through chains of real stochastic NNs (tasklevel-models) with the pouring
//! dimensions (2, 3, 5, 4, 2), actions of 1 and 2 dimensions at stages 0 and 1: the
//! backward pass against finite differences of the full `J` (and of `J` at frozen
//! covariances for models without moment gradients), and DDP against a 21×21×21 grid.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use nalgebra::DMatrix;
use std::sync::Arc;
use tasklevel_ddp::*;
use tasklevel_models::{
    GaussianBatch, ModelError, ModelTape, Precision, PredictionBatch, StochasticModel,
};

/// Central differences of `J` at every parameter of every column of `params`, and the
/// worst relative error of the backward pass's gradient against them.
fn worst_error_to_fd(ev: &Evaluator<'_>, params: &DMatrix<f64>, frozen: bool) -> f64 {
    let (reference, g) = ev.evaluate_with_gradient(params).unwrap();
    let value = |p: &DMatrix<f64>, j: usize| {
        if frozen {
            ev.evaluate_frozen(p, &reference).unwrap().value[j]
        } else {
            ev.evaluate(p).unwrap().value[j]
        }
    };
    let mut worst: f64 = 0.0;
    for j in 0..params.ncols() {
        for i in 0..params.nrows() {
            let h = 1e-6;
            let mut pp = params.clone();
            pp[(i, j)] += h;
            let up = value(&pp, j);
            pp[(i, j)] -= 2.0 * h;
            let fd = (up - value(&pp, j)) / (2.0 * h);
            worst = worst.max((fd - g[(i, j)]).abs() / (1.0 + fd.abs()));
        }
    }
    worst
}

/// A model that keeps its moment gradients to itself, as the LWR has none: the planner
/// must fall back to the mean-only backward pass for it.
struct WithoutMomentGradients(Arc<dyn StochasticModel>);

impl StochasticModel for WithoutMomentGradients {
    fn input_dim(&self) -> usize {
        self.0.input_dim()
    }
    fn output_dim(&self) -> usize {
        self.0.output_dim()
    }
    fn is_predictable(&self) -> bool {
        self.0.is_predictable()
    }
    fn predict(&self, inputs: &GaussianBatch) -> Result<PredictionBatch, ModelError> {
        self.0.predict(inputs)
    }
    fn predict_with_tape(
        &self,
        inputs: &GaussianBatch,
    ) -> Result<(PredictionBatch, ModelTape), ModelError> {
        self.0.predict_with_tape(inputs)
    }
    fn vjp_mean(&self, tape: &ModelTape, g: &DMatrix<f64>) -> Result<DMatrix<f64>, ModelError> {
        self.0.vjp_mean(tape, g)
    }
}

#[test]
fn gradient_is_the_full_j_s_through_nns_in_every_covariance_mode() {
    // Precise special functions so that finite differences are meaningful.
    let chain = nn_chain(11, &[32, 32], 40, 600, true);
    let params = DMatrix::from_column_slice(
        3,
        4,
        &[
            0.2, -0.3, 0.1, 0.7, 0.4, -0.1, 0.5, 0.0, 0.3, 0.9, -0.45, 0.35,
        ],
    );
    let mut hidden = chain.clone();
    for n in 0..4 {
        let m = Arc::clone(chain.model(n).unwrap());
        hidden
            .set_model(n, Arc::new(WithoutMomentGradients(m)))
            .unwrap();
    }
    for covariance in [
        CovPropagation::Diagonal,
        CovPropagation::Full,
        CovPropagation::OwnError,
        CovPropagation::MeanOnly,
    ] {
        for (kappa, method) in [
            (0.0, ExpectationMethod::Auto),
            (0.5, ExpectationMethod::Auto),
            (-0.5, ExpectationMethod::unscented()),
        ] {
            let cfg = EvalConfig {
                kappa,
                expectation: method,
                covariance,
                ..EvalConfig::default()
            };
            let ev = Evaluator::new(&chain, 0, &[0.3, -0.6], cfg).unwrap();
            assert!(ev.exact_gradient());
            let full = worst_error_to_fd(&ev, &params, false);
            // Without moment gradients: exact at frozen covariances only.
            let without = Evaluator::new(&hidden, 0, &[0.3, -0.6], cfg).unwrap();
            assert!(!without.exact_gradient());
            let frozen = worst_error_to_fd(&without, &params, true);
            let unfrozen = worst_error_to_fd(&without, &params, false);
            println!(
                "{covariance:?} κ {kappa} {method:?}: relative error to FD of the full J \
                 {full:.2e}; mean-only backward pass to FD at frozen covariances \
                 {frozen:.2e}, to the full J {unfrozen:.2e}"
            );
            assert!(full < 1e-6, "{covariance:?} κ {kappa}: {full:e}");
            assert!(frozen < 1e-5, "{covariance:?} κ {kappa}: frozen {frozen:e}");
            // Where covariances reach the objective, ignoring how they move is visibly
            // wrong (what the full gradient mends).
            if covariance != CovPropagation::MeanOnly {
                assert!(
                    unfrozen > 10.0 * full,
                    "{covariance:?} κ {kappa}: {unfrozen:e}"
                );
            }
        }
    }
}

#[test]
fn ddp_within_one_percent_of_grid_on_nn_chains() {
    // 99% criterion as a relative gap that is right for negative returns:
    // (J_grid − J_ddp)/|J_grid| ≤ 0.01, i.e. J_ddp ≥ J_grid − 0.01·|J_grid|.
    let planner = DdpPlanner::default();
    let grid = GridSearch::new(21);
    let mut worst: f64 = f64::NEG_INFINITY;
    let mut worst_range: f64 = f64::NEG_INFINITY;
    for seed in 0..12u64 {
        let chain = nn_chain(100 + seed, &[32, 32], 40, 600, false);
        for x0 in [[0.2, -0.4], [-0.7, 0.5]] {
            let g = grid
                .plan(&chain, 0, &x0, EvalConfig::default(), &[])
                .unwrap();
            let d = planner.plan(&chain, 0, &x0, &[]).unwrap();
            let gap = relative_gap(d.value, g.value);
            worst = worst.max(gap);
            // Also on the scale of the problem: the gap over the grid's range of J.
            let ev = Evaluator::new(&chain, 0, &x0, EvalConfig::default()).unwrap();
            worst_range = worst_range.max((g.value - d.value) / (g.value - grid_min(&ev)));
            println!(
                "seed {seed} x0 {x0:?}: grid J {:.6} ({} plans), DDP J {:.6} ({} evaluations, {} iterations), gap {gap:.2e}",
                g.value, g.stats.evaluations, d.value, d.stats.evaluations, d.stats.iterations
            );
            assert_eq!(g.stats.evaluations, 21 * 21 * 21 + 1);
            assert!(gap <= 0.01, "DDP J {} vs grid J {}", d.value, g.value);
            // Re-plan at stage 1 from the predicted mean: no worse than keeping the old
            // stage-1 action (the warm start) from that observed state.
            let x1 = d.state(1).unwrap().mean.as_slice().to_vec();
            let r = planner.replan(&chain, 1, &x1, &d, &[]).unwrap();
            let keep = Evaluator::new(&chain, 1, &x1, EvalConfig::default())
                .unwrap()
                .evaluate(&DMatrix::from_column_slice(
                    2,
                    1,
                    d.action(1).unwrap().as_slice(),
                ))
                .unwrap()
                .value[0];
            assert!(
                r.value >= keep,
                "re-plan {} vs keeping the plan {keep}",
                r.value
            );
            assert_eq!(r.action(0), None);
        }
    }
    println!(
        "worst relative gap to the grid: {worst:.2e} (on the grid's range of J: {worst_range:.2e})"
    );
}

/// Plans over models whose predictions run in f32 (`Precision::F32`), judged on the
/// same models in f64: the f32 plan's actions are within 1% of the f64 grid's best J,
/// and its J moves by far less than that between the two precisions.
#[test]
fn ddp_with_f32_products_stays_within_one_percent_of_the_f64_grid() {
    let planner = DdpPlanner::default();
    let grid = GridSearch::new(21);
    let (mut worst, mut worst_shift) = (f64::NEG_INFINITY, 0.0f64);
    for seed in 0..4u64 {
        let chain64 = nn_chain(100 + seed, &[32, 32], 40, 600, false);
        let chain32 = nn_chain_in(100 + seed, &[32, 32], 40, 600, false, Precision::F32);
        for x0 in [[0.2, -0.4], [-0.7, 0.5]] {
            let g = grid
                .plan(&chain64, 0, &x0, EvalConfig::default(), &[])
                .unwrap();
            let d = planner.plan(&chain32, 0, &x0, &[]).unwrap();
            let actions: Vec<f64> = (0..2)
                .flat_map(|n| d.action(n).unwrap().as_slice().to_vec())
                .collect();
            let params = DMatrix::from_column_slice(3, 1, &actions);
            let on64 = Evaluator::new(&chain64, 0, &x0, EvalConfig::default())
                .unwrap()
                .evaluate(&params)
                .unwrap()
                .value[0];
            let gap = relative_gap(on64, g.value);
            let shift = (on64 - d.value).abs() / g.value.abs().max(1e-12);
            println!(
                "seed {seed} x0 {x0:?}: f64 grid J {:.6}, f32 plan J {:.6} (in f64 {on64:.6}), gap {gap:.2e}, shift {shift:.1e}",
                g.value, d.value
            );
            assert!(
                gap <= 0.01,
                "f32 plan J {on64} (in f64) vs grid J {}",
                g.value
            );
            worst = worst.max(gap);
            worst_shift = worst_shift.max(shift);
        }
    }
    println!("worst gap {worst:.2e}, worst f32/f64 shift of J {worst_shift:.1e}");
    assert!(worst_shift < 1e-4, "f32 moved J by {worst_shift:e} of |J|");
}

/// The lowest J on the 21³ grid.
fn grid_min(ev: &Evaluator<'_>) -> f64 {
    let (lo, hi) = ev.param_bounds();
    let g = 21;
    let p = DMatrix::from_fn(3, g * g * g, |i, j| {
        let k = (j / g.pow(i as u32)) % g;
        lo[i] + (hi[i] - lo[i]) * k as f64 / (g - 1) as f64
    });
    ev.evaluate(&p)
        .unwrap()
        .value
        .into_iter()
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn deterministic_through_nns() {
    let chain = nn_chain(5, &[32, 32], 30, 300, false);
    let cfg = DdpConfig {
        seed: 9,
        ..DdpConfig::default()
    };
    let a = DdpPlanner::new(cfg.clone())
        .plan(&chain, 0, &[0.1, 0.1], &[])
        .unwrap();
    let b = DdpPlanner::new(cfg)
        .plan(&chain, 0, &[0.1, 0.1], &[])
        .unwrap();
    assert_eq!(a.actions, b.actions);
    assert_eq!(a.value.to_bits(), b.value.to_bits());
    assert_eq!(a.states, b.states);
    for s in &a.states[1..] {
        assert!(s.cov.iter().all(|v| v.is_finite()));
        assert!(s.cov.diagonal().iter().all(|v| *v >= 0.0));
    }
    // Splitting batches over threads changes nothing.
    let threaded = DdpConfig {
        seed: 9,
        eval: EvalConfig {
            threads: 3,
            ..EvalConfig::default()
        },
        ..DdpConfig::default()
    };
    let c = DdpPlanner::new(threaded)
        .plan(&chain, 0, &[0.1, 0.1], &[])
        .unwrap();
    assert_eq!(a.actions, c.actions);
    assert_eq!(a.value.to_bits(), c.value.to_bits());
    let params = DMatrix::from_fn(3, 19, |i, j| 0.03 * (i + 2 * j) as f64 - 0.2);
    let one = Evaluator::new(&chain, 0, &[0.1, 0.1], EvalConfig::default()).unwrap();
    let two = Evaluator::new(
        &chain,
        0,
        &[0.1, 0.1],
        EvalConfig {
            threads: 2,
            ..EvalConfig::default()
        },
    )
    .unwrap();
    let (e1, g1) = one.evaluate_with_gradient(&params).unwrap();
    let (e2, g2) = two.evaluate_with_gradient(&params).unwrap();
    assert_eq!(e1, e2);
    assert_eq!(g1, g2);
    assert_eq!(
        one.evaluate(&params).unwrap(),
        two.evaluate(&params).unwrap()
    );
}
