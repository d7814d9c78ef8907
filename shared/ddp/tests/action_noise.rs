//! Actions carried out with a spread around the commanded value (`ChainBuilder::
//! action_noise`): the expected reward against Monte Carlo over executed actions, the
//! gradient against finite differences, and the checks of the setting.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use std::sync::Arc;
use tasklevel_ddp::*;

/// x0 (1) →[a (2) in [-2, 2]²] x1 (2), linear-Gaussian; reward −Σ w (x1 − t)².
fn one_stage(noise: Option<Vec<f64>>) -> (Chain, LinearGaussianModel) {
    let mut rng = StdRng::seed_from_u64(4);
    let model = linear(&mut rng, 3, 2, 0.02);
    let mut b = Chain::builder(vec![1, 2])
        .model(0, Arc::new(model.clone()))
        .action(0, Bounds::new(vec![-2.0; 2], vec![2.0; 2]).unwrap())
        .reward(
            1,
            Arc::new(QuadraticReward::target(vec![0.3, -0.2], vec![4.0, 1.0]).unwrap()),
        );
    if let Some(sd) = noise {
        b = b.action_noise(0, sd);
    }
    (b.build().unwrap(), model)
}

#[test]
fn expected_reward_matches_monte_carlo_over_executed_actions() {
    let sd = vec![0.2, 0.5];
    let (chain, model) = one_stage(Some(sd.clone()));
    let (plain, _) = one_stage(None);
    let x0 = [0.4];
    let a = [0.3, -0.6];
    let p = DMatrix::from_column_slice(2, 1, &a);
    for covariance in [CovPropagation::Diagonal, CovPropagation::Full] {
        let cfg = EvalConfig {
            covariance,
            ..EvalConfig::default()
        };
        let got = Evaluator::new(&chain, 0, &x0, cfg)
            .unwrap()
            .evaluate(&p)
            .unwrap()
            .expected_return[0];
        let exact_action = Evaluator::new(&plain, 0, &x0, cfg)
            .unwrap()
            .evaluate(&p)
            .unwrap()
            .expected_return[0];
        // Monte Carlo: draw the executed action and the model's own noise.
        let mut rng = StdRng::seed_from_u64(9);
        let q = model
            .q()
            .clone()
            .cholesky()
            .expect("q is positive definite")
            .l();
        let n = 200_000;
        let (mut sum, mut sum2) = (0.0, 0.0);
        for _ in 0..n {
            let ex: Vec<f64> = (0..2)
                .map(|i| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    a[i] + sd[i] * z
                })
                .collect();
            let input = DVector::from_vec(vec![x0[0], ex[0], ex[1]]);
            let z = DVector::from_fn(2, |_, _| -> f64 { StandardNormal.sample(&mut rng) });
            let x1 = model.a() * input + model.b() + &q * z;
            let r = -4.0 * (x1[0] - 0.3).powi(2) - (x1[1] + 0.2).powi(2);
            sum += r;
            sum2 += r * r;
        }
        let mean = sum / n as f64;
        let se = ((sum2 / n as f64 - mean * mean) / n as f64).sqrt();
        assert!(
            (got - mean).abs() < 4.0 * se,
            "{covariance:?}: evaluated {got}, Monte Carlo {mean} ± {se}"
        );
        assert!(
            got < exact_action - 10.0 * se,
            "the spread must cost: {got} vs {exact_action} without it"
        );
    }
}

#[test]
fn gradient_with_action_noise_matches_finite_differences() {
    let (chain, _) = one_stage(Some(vec![0.2, 0.5]));
    let ev = Evaluator::new(&chain, 0, &[0.4], EvalConfig::default()).unwrap();
    let params = DMatrix::from_column_slice(2, 3, &[0.3, -0.6, -1.0, 1.2, 1.5, 0.1]);
    assert_gradient_matches_fd(&ev, &params, "with action noise");
}

#[test]
fn action_noise_must_fit_the_action_and_be_finite() {
    let m = LinearGaussianModel::new(
        DMatrix::zeros(1, 3),
        DVector::zeros(1),
        DMatrix::zeros(1, 1),
    )
    .unwrap();
    for (sd, why) in [
        (vec![0.1], "noise values"),
        (vec![0.1, -1.0], "finite and >= 0"),
        (vec![f64::NAN, 0.1], "finite and >= 0"),
    ] {
        let err = Chain::builder(vec![1, 1])
            .model(0, Arc::new(m.clone()))
            .action(0, Bounds::unit(2).unwrap())
            .action_noise(0, sd.clone())
            .build()
            .expect_err("bad noise");
        assert!(err.to_string().contains(why), "{sd:?}: {err}");
    }
    let chain = Chain::builder(vec![1, 1])
        .model(0, Arc::new(m))
        .action(0, Bounds::unit(2).unwrap())
        .action_noise(0, vec![0.0, 0.0])
        .build()
        .unwrap();
    assert!(chain.action_noise(0).is_none(), "all zero: exact");
}
