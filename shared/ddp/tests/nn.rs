//! Planning through chains of real stochastic NNs (tasklevel-models) with the pouring
//! dimensions (2, 3, 5, 4, 2), actions of 1 and 2 dimensions at stages 0 and 1: the
//! backward pass against finite differences, and DDP against a 21×21×21 grid.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use nalgebra::DMatrix;
use tasklevel_ddp::*;

#[test]
fn gradient_matches_finite_differences_through_nns() {
    // Precise special functions so that finite differences are meaningful.
    let chain = nn_chain(11, &[32, 32], 40, 600, true);
    for (kappa, method) in [
        (0.0, ExpectationMethod::Auto),
        (0.5, ExpectationMethod::Auto),
        (-0.5, ExpectationMethod::unscented()),
    ] {
        let cfg = EvalConfig {
            kappa,
            expectation: method,
            ..EvalConfig::default()
        };
        let ev = Evaluator::new(&chain, 0, &[0.3, -0.6], cfg).unwrap();
        let params = DMatrix::from_column_slice(
            3,
            4,
            &[
                0.2, -0.3, 0.1, 0.7, 0.4, -0.1, 0.5, 0.0, 0.3, 0.9, -0.45, 0.35,
            ],
        );
        let (reference, g) = ev.evaluate_with_gradient(&params).unwrap();
        let mut worst_frozen: f64 = 0.0;
        let mut full_dot = 0.0;
        let (mut full_n, mut g_n) = (0.0, 0.0);
        for j in 0..params.ncols() {
            for i in 0..3 {
                let h = 1e-6;
                let mut pp = params.clone();
                pp[(i, j)] += h;
                let fp = ev.evaluate_frozen(&pp, &reference).unwrap().value[j];
                let jp = ev.evaluate(&pp).unwrap().value[j];
                pp[(i, j)] -= 2.0 * h;
                let fm = ev.evaluate_frozen(&pp, &reference).unwrap().value[j];
                let jm = ev.evaluate(&pp).unwrap().value[j];
                let fd_frozen = (fp - fm) / (2.0 * h);
                let fd_full = (jp - jm) / (2.0 * h);
                let err = (fd_frozen - g[(i, j)]).abs() / (1.0 + fd_frozen.abs());
                worst_frozen = worst_frozen.max(err);
                assert!(
                    err < 1e-5,
                    "κ {kappa} {method:?} ({i},{j}): FD {fd_frozen} vs backward {}",
                    g[(i, j)]
                );
                full_dot += fd_full * g[(i, j)];
                full_n += fd_full * fd_full;
                g_n += g[(i, j)] * g[(i, j)];
            }
        }
        let cosine = full_dot / (full_n.sqrt() * g_n.sqrt());
        println!(
            "κ {kappa} {method:?}: worst relative error vs FD at frozen covariances {worst_frozen:.2e}; \
             cosine to FD of the full J (covariances moving) {cosine:.4}"
        );
        // The backward pass ignores how covariances move with the actions; it must
        // still point the same way as the full gradient.
        assert!(cosine > 0.9, "cosine {cosine}");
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
            let g = grid.plan(&chain, 0, &x0, EvalConfig::default()).unwrap();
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
