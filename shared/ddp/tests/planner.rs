//! Planner tests on chains with known answers: the analytic linear-Gaussian chain,
//! a two-peak reward, bounds, stages without action, re-planning and determinism.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use nalgebra::{DMatrix, DVector};
use proptest::prelude::*;
use rand::SeedableRng;
use rand::rngs::StdRng;
use std::sync::Arc;
use tasklevel_ddp::*;
use tasklevel_models::StochasticModel;

/// An analytic problem: x0 (2) →[a0 (1)] x1 (3) →[a1 (2)] x2 (2) → x3 (2), all stages
/// linear-Gaussian; quadratic rewards on x1 and x3. With diagonal propagation the
/// covariances do not depend on the actions, so `J(a)` is a concave quadratic whose
/// maximiser solves a least-squares problem.
struct Analytic {
    chain: Chain,
    x0: DVector<f64>,
    a_star: DVector<f64>,
    j_star: f64,
    covs: Vec<DMatrix<f64>>,
}

fn analytic(seed: u64) -> Analytic {
    let mut rng = StdRng::seed_from_u64(seed);
    loop {
        let m0 = linear(&mut rng, 3, 3, 0.01);
        let m1 = linear(&mut rng, 5, 2, 0.01);
        let m2 = linear(&mut rng, 2, 2, 0.01);
        let x0 = DVector::<f64>::from_vec(vec![0.3, -0.4]);
        let t1 = DVector::from_vec(vec![0.2, -0.1, 0.4]);
        let w1 = DVector::<f64>::from_vec(vec![1.0, 0.5, 2.0]);
        let t3 = DVector::from_vec(vec![-0.3, 0.6]);
        let w3 = DVector::<f64>::from_vec(vec![10.0, 5.0]);
        // Means as affine functions of a = (a0, a1): μ_k = M_k a + c_k.
        let (a0x, a0a) = (m0.a().columns(0, 2), m0.a().columns(2, 1));
        let (a1x, a1a) = (m1.a().columns(0, 3), m1.a().columns(3, 2));
        let mut m_1 = DMatrix::zeros(3, 3);
        m_1.columns_mut(0, 1).copy_from(&a0a);
        let c_1 = a0x * &x0 + m0.b();
        let mut m_2 = a1x * &m_1;
        let upd = m_2.columns(1, 2) + a1a;
        m_2.columns_mut(1, 2).copy_from(&upd);
        let c_2 = a1x * &c_1 + m1.b();
        let m_3 = m2.a() * &m_2;
        let c_3 = m2.a() * &c_2 + m2.b();
        // Residuals r = S (M a + c − t) with S = diag(√w); J = −|r|² − Σ tr(W Σ).
        let mut jm = DMatrix::<f64>::zeros(5, 3);
        let mut r0 = DVector::<f64>::zeros(5);
        for i in 0..3 {
            let s = w1[i].sqrt();
            jm.row_mut(i).copy_from(&(m_1.row(i) * s));
            r0[i] = s * (c_1[i] - t1[i]);
        }
        for i in 0..2 {
            let s = w3[i].sqrt();
            jm.row_mut(3 + i).copy_from(&(m_3.row(i) * s));
            r0[3 + i] = s * (c_3[i] - t3[i]);
        }
        let a_star = (jm.transpose() * &jm)
            .cholesky()
            .expect("full rank")
            .solve(&(-jm.transpose() * &r0));
        let interior = a_star[0].abs() < 1.5 && a_star[1].abs() < 1.5 && a_star[2].abs() < 1.5;
        let cond = {
            let e = (jm.transpose() * &jm).symmetric_eigenvalues();
            e.max() / e.min()
        };
        if !interior || cond > 1e3 {
            continue;
        }
        let diag = |m: &DMatrix<f64>| DMatrix::from_diagonal(&m.diagonal());
        let s1 = m0.q().clone();
        let s2 = m1.a().columns(0, 3) * diag(&s1) * m1.a().columns(0, 3).transpose() + m1.q();
        let s3 = m2.a() * diag(&s2) * m2.a().transpose() + m2.q();
        let r = &jm * &a_star + &r0;
        let tr = |w: &DVector<f64>, s: &DMatrix<f64>| {
            (0..w.len()).map(|i| w[i] * s[(i, i)]).sum::<f64>()
        };
        let j_star = -r.norm_squared() - tr(&w1, &s1) - tr(&w3, &s3);
        let chain = Chain::builder(vec![2, 3, 2, 2])
            .model(0, Arc::new(m0))
            .model(1, Arc::new(m1))
            .model(2, Arc::new(m2))
            .action(0, Bounds::new(vec![-2.0], vec![2.0]).unwrap())
            .action(1, Bounds::new(vec![-2.0, -2.0], vec![2.0, 2.0]).unwrap())
            .reward(
                1,
                Arc::new(
                    QuadraticReward::target(t1.as_slice().to_vec(), w1.as_slice().to_vec())
                        .unwrap(),
                ),
            )
            .reward(
                3,
                Arc::new(
                    QuadraticReward::target(t3.as_slice().to_vec(), w3.as_slice().to_vec())
                        .unwrap(),
                ),
            )
            .build()
            .unwrap();
        return Analytic {
            chain,
            x0,
            a_star,
            j_star,
            covs: vec![s1, s2, s3],
        };
    }
}

/// The plan's actions (a0, a1) of the analytic chain as one vector.
fn flat(plan: &Plan) -> DVector<f64> {
    DVector::from_vec(vec![
        plan.action(0).unwrap()[0],
        plan.action(1).unwrap()[0],
        plan.action(1).unwrap()[1],
    ])
}

#[test]
fn analytic_chain_optimum_found() {
    for seed in 0..5 {
        let p = analytic(seed);
        let plan = DdpPlanner::default()
            .plan(&p.chain, 0, p.x0.as_slice(), &[])
            .unwrap();
        let a = flat(&plan);
        let err = (&a - &p.a_star).amax();
        println!(
            "seed {seed}: |a − a*|∞ = {err:.2e}, J = {:.10}, J* = {:.10}, iterations {}",
            plan.value, p.j_star, plan.stats.iterations
        );
        assert!(err < 1e-4, "seed {seed}: a = {a}, a* = {}", p.a_star);
        assert!((plan.value - p.j_star).abs() < 1e-8 * (1.0 + p.j_star.abs()));
        for (k, s) in p.covs.iter().enumerate() {
            let got = &plan.state(k + 1).unwrap().cov;
            assert!((got - s).amax() < 1e-12, "covariance of x{}", k + 1);
        }
        assert!(plan.action(2).is_none());
        assert_eq!(plan.states.len(), 4);
    }
}

#[test]
fn analytic_chain_other_step_rules() {
    let p = analytic(1);
    for (rule, iters, tol) in [
        (StepRule::backtracking(), 300, 1e-3),
        (StepRule::adam(), 500, 1e-2),
    ] {
        let cfg = DdpConfig {
            step: rule,
            max_iterations: iters,
            value_tolerance: 1e-12,
            ..DdpConfig::default()
        };
        let plan = DdpPlanner::new(cfg)
            .plan(&p.chain, 0, p.x0.as_slice(), &[])
            .unwrap();
        let a = [
            plan.action(0).unwrap()[0],
            plan.action(1).unwrap()[0],
            plan.action(1).unwrap()[1],
        ];
        let err = (DVector::from_row_slice(&a) - &p.a_star).amax();
        println!(
            "{rule:?}: |a − a*|∞ = {err:.2e}, iterations {}",
            plan.stats.iterations
        );
        assert!(err < tol, "{rule:?}: {err}");
    }
}

#[test]
fn gradient_is_exact_for_linear_chain() {
    // Covariances do not depend on actions here, so the backward pass is the exact
    // gradient of the full J; check against central differences.
    let p = analytic(2);
    for method in [
        ExpectationMethod::Auto,
        ExpectationMethod::SecondOrder,
        ExpectationMethod::unscented(),
    ] {
        let cfg = EvalConfig {
            expectation: method,
            ..EvalConfig::default()
        };
        let ev = Evaluator::new(&p.chain, 0, p.x0.as_slice(), cfg).unwrap();
        let params = DMatrix::from_column_slice(3, 2, &[0.1, -0.3, 0.7, -1.0, 0.2, 0.05]);
        assert_eq!(ev.evaluate(&params).unwrap().value.len(), 2);
        assert_gradient_matches_fd(&ev, &params, &format!("{method:?}"));
    }
}

fn two_peaks() -> Chain {
    // x0 (1, unused) →[a (1) in [0, 1]] x1 = a; reward: a wide peak of height 1 at 0.25
    // and a narrow one of height 1.5 at 0.8.
    let model = LinearGaussianModel::new(
        DMatrix::from_row_slice(1, 2, &[0.0, 1.0]),
        DVector::zeros(1),
        DMatrix::zeros(1, 1),
    )
    .unwrap();
    let reward = Bumps {
        peaks: vec![(vec![0.25], 1.0, 0.12), (vec![0.8], 1.5, 0.02)],
    };
    Chain::builder(vec![1, 1])
        .model(0, Arc::new(model))
        .action(0, Bounds::unit(1).unwrap())
        .reward(1, Arc::new(reward))
        .build()
        .unwrap()
}

#[test]
fn multistart_finds_narrow_higher_peak() {
    let chain = two_peaks();
    let seeds = 200;
    let rate = |starts: usize| {
        let mut hits = 0;
        for seed in 0..seeds {
            let cfg = DdpConfig {
                random_starts: starts,
                screening: 0,
                seed,
                ..DdpConfig::default()
            };
            let plan = DdpPlanner::new(cfg).plan(&chain, 0, &[0.0], &[]).unwrap();
            if (plan.action(0).unwrap()[0] - 0.8).abs() < 1e-3 {
                hits += 1;
            }
        }
        hits as f64 / seeds as f64
    };
    // The narrow peak's basin is ~27% of the range: a single start finds it in about a
    // quarter of the seeds, k starts in about 1 − 0.73^k (8: ~0.9, 16: ~0.99).
    let single = rate(1);
    let multi = rate(16);
    // The default configuration (a screen of 4096 grid plans refined by a beam search).
    let mut hits = 0;
    for seed in 0..seeds {
        let cfg = DdpConfig {
            seed,
            ..DdpConfig::default()
        };
        let plan = DdpPlanner::new(cfg).plan(&chain, 0, &[0.0], &[]).unwrap();
        if (plan.action(0).unwrap()[0] - 0.8).abs() < 1e-3 {
            hits += 1;
        }
    }
    let default = hits as f64 / seeds as f64;
    println!(
        "higher peak found: single start {single:.3}, 16 starts {multi:.3}, default config {default:.3}"
    );
    assert!(default >= 0.95, "default rate {default}");
    assert!(multi >= 0.95, "multi-start rate {multi}");
    assert!(single < 0.5, "single-start rate {single}");
}

#[test]
fn stages_without_action_and_replanning() {
    // x0 (2) → x1 (2) [no action] →[a1 (2)] x2 (2) → x3 (1) [no action]; reward on x3.
    let mut rng = StdRng::seed_from_u64(7);
    let m0 = linear(&mut rng, 2, 2, 0.01);
    let m1 = linear(&mut rng, 4, 2, 0.01);
    let m2 = linear(&mut rng, 2, 1, 0.01);
    let reward = Bumps {
        peaks: vec![(vec![0.4], 1.0, 0.5)],
    };
    let chain = Chain::builder(vec![2, 2, 2, 1])
        .model(0, Arc::new(m0))
        .model(1, Arc::new(m1.clone()))
        .model(2, Arc::new(m2))
        .action(1, Bounds::new(vec![-1.0, -1.0], vec![1.0, 1.0]).unwrap())
        .reward(3, Arc::new(reward))
        .build()
        .unwrap();
    let x0 = [0.2, -0.1];
    let planner = DdpPlanner::default();
    let plan = planner.plan(&chain, 0, &x0, &[]).unwrap();
    assert!(plan.action(0).is_none() && plan.action(2).is_none());
    let a1 = plan.action(1).unwrap().clone();
    let grid = GridSearch::new(41)
        .plan(&chain, 0, &x0, EvalConfig::default(), &[])
        .unwrap();
    println!(
        "no-action chain: DDP J {} grid J {}",
        plan.value, grid.value
    );
    assert!(plan.value >= grid.value - 1e-9);

    // Observe x1 away from its prediction and re-plan from stage 1.
    let x1: Vec<f64> = plan
        .state(1)
        .unwrap()
        .mean
        .iter()
        .map(|v| v + 0.3)
        .collect();
    let re = planner.replan(&chain, 1, &x1, &plan, &[]).unwrap();
    assert_eq!(re.stage, 1);
    assert_eq!(re.stats.starts, 1 + DdpConfig::default().random_starts);
    assert!(re.stats.evaluations > re.stats.starts);
    let ev = Evaluator::new(&chain, 1, &x1, EvalConfig::default()).unwrap();
    let old = ev
        .evaluate(&DMatrix::from_column_slice(2, 1, a1.as_slice()))
        .unwrap()
        .value[0];
    println!(
        "re-plan from observed x1: old actions J {old}, re-planned J {}",
        re.value
    );
    assert!(re.value >= old);
    assert_eq!(re.states.len(), 3);
    assert_eq!(re.states[0].mean.as_slice(), &x1[..]);

    // Re-planning at a stage with no action left only evaluates.
    let x2 = re.state(2).unwrap().mean.as_slice().to_vec();
    let last = planner.replan(&chain, 2, &x2, &re, &[]).unwrap();
    assert!(last.actions.iter().all(Option::is_none));
    assert!(last.value.is_finite());
    assert_eq!(last.stats.iterations, 0);
}

#[test]
fn full_covariance_propagation_and_uncertain_observation() {
    // Linear stages: with full propagation the predicted covariances are exact,
    // Σ_{k+1} = A_x Σ_k A_xᵀ + Q (the action is deterministic).
    let mut rng = StdRng::seed_from_u64(5);
    let m0 = linear(&mut rng, 3, 2, 0.02);
    let m1 = linear(&mut rng, 2, 2, 0.02);
    let chain = Chain::builder(vec![2, 2, 2])
        .model(0, Arc::new(m0.clone()))
        .model(1, Arc::new(m1.clone()))
        .action(0, Bounds::unit(1).unwrap())
        .reward(
            2,
            Arc::new(QuadraticReward::target(vec![0.1, 0.2], vec![1.0, 2.0]).unwrap()),
        )
        .build()
        .unwrap();
    let sx = DMatrix::from_row_slice(2, 2, &[0.04, 0.01, 0.01, 0.02]);
    let params = DMatrix::from_element(1, 1, 0.3);
    for (prop, full) in [
        (CovPropagation::Full, true),
        (CovPropagation::Diagonal, false),
    ] {
        let cfg = EvalConfig {
            covariance: prop,
            ..EvalConfig::default()
        };
        let ev = Evaluator::new(&chain, 0, &[0.2, -0.1], cfg)
            .unwrap()
            .with_state_cov(sx.clone())
            .unwrap();
        let e = ev.evaluate(&params).unwrap();
        let a0 = m0.a().columns(0, 2);
        let s0 = if full {
            sx.clone()
        } else {
            DMatrix::from_diagonal(&sx.diagonal())
        };
        let s1 = a0 * s0 * a0.transpose() + m0.q();
        let s1_in = if full {
            s1.clone()
        } else {
            DMatrix::from_diagonal(&s1.diagonal())
        };
        let s2 = m1.a() * s1_in * m1.a().transpose() + m1.q();
        assert_eq!(e.states[0].cov[0], sx);
        assert!((&e.states[1].cov[0] - &s1).amax() < 1e-14);
        assert!((&e.states[2].cov[0] - &s2).amax() < 1e-14);
        // The expected reward uses the full covariance of x2.
        let r = QuadraticReward::target(vec![0.1, 0.2], vec![1.0, 2.0]).unwrap();
        let mu2 = e.states[2]
            .mean
            .column(0)
            .iter()
            .copied()
            .collect::<Vec<_>>();
        let exact = r.value(&mu2) - s2[(0, 0)] - 2.0 * s2[(1, 1)];
        assert!((e.value[0] - exact).abs() < 1e-12);
    }
}

#[test]
fn mean_only_plans_on_the_chain_of_model_means() {
    // Linear stages with noise and an uncertain observation: mean-only evaluation is the
    // reward at A1 (A0 [x; a] + b0) + b1, with no variance term and zero covariances.
    let mut rng = StdRng::seed_from_u64(6);
    let m0 = linear(&mut rng, 3, 2, 0.05);
    let m1 = linear(&mut rng, 2, 2, 0.05);
    let r = QuadraticReward::target(vec![0.1, 0.2], vec![1.0, 2.0]).unwrap();
    let chain = Chain::builder(vec![2, 2, 2])
        .model(0, Arc::new(m0.clone()))
        .model(1, Arc::new(m1.clone()))
        .action(0, Bounds::unit(1).unwrap())
        .reward(2, Arc::new(r.clone()))
        .build()
        .unwrap();
    let cfg = EvalConfig {
        covariance: CovPropagation::MeanOnly,
        ..EvalConfig::default()
    };
    let x0 = [0.2, -0.1];
    let ev = Evaluator::new(&chain, 0, &x0, cfg)
        .unwrap()
        .with_state_cov(DMatrix::from_diagonal_element(2, 2, 0.03))
        .unwrap();
    let params = DMatrix::from_row_slice(1, 3, &[0.0, 0.3, 0.9]);
    let e = ev.evaluate(&params).unwrap();
    for j in 0..3 {
        let x1 = m0.a() * DVector::from_vec(vec![x0[0], x0[1], params[(0, j)]]) + m0.b();
        let x2 = m1.a() * &x1 + m1.b();
        assert!((e.states[2].mean.column(j) - &x2).amax() < 1e-14);
        for k in 0..3 {
            assert_eq!(e.states[k].cov[j].amax(), 0.0, "state {k} plan {j}");
        }
        let want = r.value(x2.as_slice());
        assert!(
            (e.value[j] - want).abs() < 1e-12,
            "{} vs {want}",
            e.value[j]
        );
    }
    // Own error: the same means, and the reward's expectation takes the last model's
    // own noise Q1 (for this reward E[R] = R(μ) − Q1₀₀ − 2·Q1₁₁), nothing inherited.
    let own = Evaluator::new(
        &chain,
        0,
        &x0,
        EvalConfig {
            covariance: CovPropagation::OwnError,
            ..EvalConfig::default()
        },
    )
    .unwrap()
    .with_state_cov(DMatrix::from_diagonal_element(2, 2, 0.03))
    .unwrap()
    .evaluate(&params)
    .unwrap();
    for j in 0..3 {
        assert_eq!(own.states[2].mean.column(j), e.states[2].mean.column(j));
        assert!((&own.states[2].cov[j] - m1.q()).amax() < 1e-15);
        assert!((&own.states[1].cov[j] - m0.q()).amax() < 1e-15);
        let q = m1.q();
        let want = e.value[j] - q[(0, 0)] - 2.0 * q[(1, 1)];
        assert!(
            (own.value[j] - want).abs() < 1e-12,
            "{} vs {want}",
            own.value[j]
        );
    }
    // Its gradient is the gradient of that deterministic value (finite differences).
    let (_, g) = ev.evaluate_with_gradient(&params).unwrap();
    for j in 0..3 {
        let h = 1e-6;
        let mut p = params.clone();
        p[(0, j)] += h;
        let up = ev.evaluate(&p).unwrap().value[j];
        p[(0, j)] -= 2.0 * h;
        let down = ev.evaluate(&p).unwrap().value[j];
        let fd = (up - down) / (2.0 * h);
        assert!((g[(0, j)] - fd).abs() < 1e-7, "{} vs {fd}", g[(0, j)]);
    }
}

#[test]
fn deterministic_for_a_seed() {
    let p = analytic(3);
    let chain = two_peaks();
    for seed in [1, 2] {
        let cfg = DdpConfig {
            seed,
            ..DdpConfig::default()
        };
        let a = DdpPlanner::new(cfg.clone())
            .plan(&p.chain, 0, p.x0.as_slice(), &[])
            .unwrap();
        let b = DdpPlanner::new(cfg.clone())
            .plan(&p.chain, 0, p.x0.as_slice(), &[])
            .unwrap();
        assert_eq!(a.actions, b.actions);
        assert_eq!(a.value.to_bits(), b.value.to_bits());
        assert_eq!(a.states, b.states);
        let a = DdpPlanner::new(cfg.clone())
            .plan(&chain, 0, &[0.0], &[])
            .unwrap();
        let b = DdpPlanner::new(cfg).plan(&chain, 0, &[0.0], &[]).unwrap();
        assert_eq!(a.actions, b.actions);
        assert_eq!(a.stats.evaluations, b.stats.evaluations);
    }
    let cem = Cem::default();
    let a = cem
        .plan(&chain, 0, &[0.0], EvalConfig::default(), &[])
        .unwrap();
    let b = cem
        .plan(&chain, 0, &[0.0], EvalConfig::default(), &[])
        .unwrap();
    assert_eq!(a.actions, b.actions);
}

#[test]
fn grids_refuse_warm_starts_by_name() {
    let chain = two_peaks();
    let warm = vec![vec![Some(DVector::from_vec(vec![0.0]))]];
    let ev = EvalConfig::default();
    let grid = GridSearch::new(5).plan(&chain, 0, &[0.0], ev, &warm);
    assert!(
        matches!(&grid, Err(DdpError::Invalid { what: "grid search", why }) if why.contains("got 1")),
        "{grid:?}"
    );
    let refined = RefinedGrid::default().plan(&chain, 0, &[0.0], ev, &warm);
    assert!(
        matches!(
            &refined,
            Err(DdpError::Invalid {
                what: "refined grid",
                ..
            })
        ),
        "{refined:?}"
    );
}

#[test]
fn baselines_agree_on_two_peaks() {
    let chain = two_peaks();
    let ev = EvalConfig::default();
    let grid = GridSearch::new(1001)
        .plan(&chain, 0, &[0.0], ev, &[])
        .unwrap();
    assert!((grid.action(0).unwrap()[0] - 0.8).abs() < 1e-9);
    assert_eq!(grid.stats.evaluations, 1002);
    let random = RandomSearch {
        samples: 2000,
        ..RandomSearch::default()
    }
    .plan(&chain, 0, &[0.0], ev, &[])
    .unwrap();
    assert!((random.action(0).unwrap()[0] - 0.8).abs() < 0.01);
    let cem = Cem {
        population: 100,
        iterations: 20,
        ..Cem::default()
    }
    .plan(&chain, 0, &[0.0], ev, &[])
    .unwrap();
    // CEM (a baseline) may settle on either peak; it must reach at least the wide one.
    println!("CEM a = {}, J = {}", cem.action(0).unwrap()[0], cem.value);
    assert!(cem.value > 0.999);
    // Warm-starting DDP at the grid optimum keeps it there.
    let ddp = DdpPlanner::new(DdpConfig {
        random_starts: 0,
        screening: 0,
        ..DdpConfig::default()
    })
    .plan(&chain, 0, &[0.0], std::slice::from_ref(&grid.actions))
    .unwrap();
    assert!((ddp.action(0).unwrap()[0] - 0.8).abs() < 1e-6);
    assert_eq!(ddp.stats.starts, 1);
}

#[test]
fn refined_grid_reaches_the_analytic_optimum() {
    // The coarse 11³ grid is 0.4 apart; its refinement (3 levels of 9³ grids shrinking
    // 4× each) reaches the concave optimum to a 64th of that, and never does worse.
    let p = analytic(0);
    let coarse = GridSearch::new(11)
        .plan(&p.chain, 0, p.x0.as_slice(), EvalConfig::default(), &[])
        .unwrap();
    let oracle = RefinedGrid {
        grid: GridSearch::new(11),
        cells: 4,
        ..RefinedGrid::default()
    };
    let (plan, survey) = oracle
        .plan(&p.chain, 0, p.x0.as_slice(), EvalConfig::default(), &[])
        .unwrap();
    let a = flat(&plan);
    let err = (&a - &p.a_star).amax();
    println!(
        "coarse J {:.8}, refined J {:.8}, J* {:.8}, |a − a*|∞ {err:.2e}",
        coarse.value, plan.value, p.j_star
    );
    assert_eq!(survey.grid_best, coarse.value);
    assert_eq!(survey.strict_maxima, 1);
    assert!(plan.value >= coarse.value);
    assert!(err <= 0.4 / 64.0, "{err}");
    // One local maximum: one refined cell.
    assert_eq!(plan.stats.evaluations, 11 * 11 * 11 + 3 * 9 * 9 * 9 + 1);
    // On two peaks the refined narrow peak wins.
    let (two, survey) = RefinedGrid {
        grid: GridSearch::new(21),
        ..RefinedGrid::default()
    }
    .plan(&two_peaks(), 0, &[0.0], EvalConfig::default(), &[])
    .unwrap();
    assert_eq!(survey.strict_maxima, 2);
    assert!((two.action(0).unwrap()[0] - 0.8).abs() < 1e-3);
}

#[test]
fn errors_are_returned() {
    let chain = two_peaks();
    let planner = DdpPlanner::default();
    assert!(matches!(
        planner.plan(&chain, 1, &[0.0], &[]),
        Err(DdpError::StageOutOfRange { .. })
    ));
    assert!(matches!(
        planner.plan(&chain, 0, &[0.0, 1.0], &[]),
        Err(DdpError::Dimension { .. })
    ));
    assert!(matches!(
        planner.plan(&chain, 0, &[f64::NAN], &[]),
        Err(DdpError::Invalid { .. })
    ));
    let bad_warm = vec![Some(DVector::from_vec(vec![0.1, 0.2]))];
    assert!(matches!(
        planner.plan(&chain, 0, &[0.0], &[bad_warm]),
        Err(DdpError::Dimension { .. })
    ));
    let mut missing = chain.clone();
    missing.clear_model(0).unwrap();
    assert!(matches!(
        planner.plan(&missing, 0, &[0.0], &[]),
        Err(DdpError::MissingModel(0))
    ));
    let wrong: Arc<dyn StochasticModel> = Arc::new(
        LinearGaussianModel::new(
            DMatrix::zeros(1, 3),
            DVector::zeros(1),
            DMatrix::zeros(1, 1),
        )
        .unwrap(),
    );
    assert!(matches!(
        missing.set_model(0, wrong),
        Err(DdpError::InvalidChain(_))
    ));
    assert!(
        Chain::builder(vec![1, 1])
            .reward(1, pour_reward())
            .build()
            .is_err()
    );
    assert!(Bounds::new(vec![1.0], vec![0.0]).is_err());
    assert!(Bounds::new(vec![0.0], vec![f64::INFINITY]).is_err());
    // A model that returns NaN: a numerical error, not a panic.
    let nan = LinearGaussianModel::new(
        DMatrix::from_element(1, 2, 1e308),
        DVector::zeros(1),
        DMatrix::zeros(1, 1),
    )
    .unwrap();
    let mut c = chain.clone();
    c.set_model(0, Arc::new(nan)).unwrap();
    let r = planner.plan(&c, 0, &[1e308], &[]);
    assert!(matches!(r, Err(DdpError::Numerical(_))), "{r:?}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn bounds_always_respected(
        seed in 0u64..1000,
        rule in 0usize..4,
        lo in -3.0f64..0.0,
        width in 0.0f64..2.0,
        warm in proptest::collection::vec(-10.0f64..10.0, 3),
    ) {
        let mut rng = StdRng::seed_from_u64(seed);
        let m0 = linear(&mut rng, 3, 2, 0.05);
        let m1 = linear(&mut rng, 4, 2, 0.05);
        let b0 = Bounds::new(vec![lo], vec![lo + width]).unwrap();
        let b1 = Bounds::new(vec![lo, -0.1], vec![lo + width, 0.1]).unwrap();
        let chain = Chain::builder(vec![2, 2, 2])
            .model(0, Arc::new(m0))
            .model(1, Arc::new(m1))
            .action(0, b0.clone())
            .action(1, b1.clone())
            .reward(2, Arc::new(QuadraticReward::target(vec![5.0, -5.0], vec![1.0, 1.0]).unwrap()))
            .build()
            .unwrap();
        let step = [StepRule::quasi_newton(), StepRule::backtracking(), StepRule::adam(), StepRule::adadelta()][rule];
        let cfg = DdpConfig { step, random_starts: 3, max_iterations: 30, seed, ..DdpConfig::default() };
        let warm = vec![Some(DVector::from_vec(vec![warm[0]])), Some(DVector::from_vec(vec![warm[1], warm[2]]))];
        let plans = [
            DdpPlanner::new(cfg).plan(&chain, 0, &[0.5, -0.5], std::slice::from_ref(&warm)).unwrap(),
            RandomSearch { samples: 20, ..RandomSearch::default() }.plan(&chain, 0, &[0.5, -0.5], EvalConfig::default(), std::slice::from_ref(&warm)).unwrap(),
            Cem { population: 10, elites: 3, iterations: 3, ..Cem::default() }.plan(&chain, 0, &[0.5, -0.5], EvalConfig::default(), &[warm]).unwrap(),
            GridSearch::new(3).plan(&chain, 0, &[0.5, -0.5], EvalConfig::default(), &[]).unwrap(),
        ];
        for plan in &plans {
            prop_assert!(b0.contains(plan.action(0).unwrap().as_slice()));
            prop_assert!(b1.contains(plan.action(1).unwrap().as_slice()));
        }
    }
}
