//! Expected reward of a Gaussian state against Monte Carlo with 10⁶ samples, for a
//! quadratic and a non-quadratic reward; the ½ factor of the curvature term is checked
//! by showing that the doubled term (the original code's) is rejected.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use tasklevel_ddp::expectation::{hessian_of, reward_moments};
use tasklevel_ddp::{ExpectationMethod, FnReward, QuadraticReward, Reward};

const N: usize = 1_000_000;

/// Monte Carlo mean, standard error of the mean and variance of `R(x)`.
fn monte_carlo(
    reward: &dyn Reward,
    mean: &[f64],
    cov: &DMatrix<f64>,
    seed: u64,
) -> (f64, f64, f64) {
    let d = mean.len();
    let l = cov.clone().cholesky().expect("positive definite").l();
    let mu = DVector::from_column_slice(mean);
    let mut rng = StdRng::seed_from_u64(seed);
    let (mut s1, mut s2) = (0.0, 0.0);
    let mut z = DVector::zeros(d);
    let vals: Vec<f64> = (0..N)
        .map(|_| {
            for i in 0..d {
                z[i] = StandardNormal.sample(&mut rng);
            }
            let x = &mu + &l * &z;
            reward.value(x.as_slice())
        })
        .collect();
    // Two passes for a stable variance.
    for v in &vals {
        s1 += v;
    }
    let m = s1 / N as f64;
    for v in &vals {
        s2 += (v - m) * (v - m);
    }
    let var = s2 / (N - 1) as f64;
    (m, (var / N as f64).sqrt(), var)
}

fn cov3() -> DMatrix<f64> {
    DMatrix::from_row_slice(
        3,
        3,
        &[0.09, 0.02, -0.01, 0.02, 0.04, 0.015, -0.01, 0.015, 0.06],
    )
}

#[test]
fn quadratic_reward_matches_monte_carlo() {
    let h = DMatrix::from_row_slice(3, 3, &[-4.0, 1.0, 0.5, 1.0, -2.0, 0.3, 0.5, 0.3, -3.0]);
    let r = QuadraticReward::new(0.7, vec![0.5, -1.0, 0.2], h.clone()).unwrap();
    let mean = [0.3, -0.2, 0.5];
    let cov = cov3();
    let (mc, se, mc_var) = monte_carlo(&r, &mean, &cov, 1);
    let closed = reward_moments(&r, &mean, &cov, ExpectationMethod::ClosedForm).unwrap();
    let second = reward_moments(&r, &mean, &cov, ExpectationMethod::SecondOrder).unwrap();
    let ut = reward_moments(&r, &mean, &cov, ExpectationMethod::unscented()).unwrap();
    let curvature = 0.5 * (&h * &cov).trace();
    let doubled = r.value(&mean) + 2.0 * curvature;
    println!(
        "quadratic: MC {mc:.5} ± {se:.1e}, closed {:.5}, second order {:.5}, UT {:.5}, doubled {doubled:.5}; \
         var MC {mc_var:.5} closed {:.5} UT {:.5}",
        closed.mean, second.mean, ut.mean, closed.var, ut.var
    );
    for m in [&closed, &second, &ut] {
        assert!((m.mean - mc).abs() < 4.0 * se, "{} vs MC {mc}", m.mean);
    }
    // The doubled curvature term is off by |½ tr(HΣ)| ≫ the Monte Carlo error.
    assert!((doubled - mc).abs() > 20.0 * se);
    assert!((closed.mean - second.mean).abs() < 1e-12);
    // The variance formula is exact for a quadratic of a Gaussian.
    assert!(
        (closed.var - mc_var).abs() < 0.01 * mc_var,
        "{} vs {mc_var}",
        closed.var
    );
    assert!((second.var - closed.var).abs() < 1e-12);
}

/// R(x) = exp(0.8 x₀) + cos(2 x₁) + x₀ x₂: non-quadratic with known expectation
/// E = exp(0.8μ₀ + 0.32 Σ₀₀) + cos(2μ₁) exp(−2 Σ₁₁) + μ₀μ₂ + Σ₀₂.
fn non_quadratic() -> FnReward {
    FnReward::new(
        3,
        |x| (0.8 * x[0]).exp() + (2.0 * x[1]).cos() + x[0] * x[2],
        |x| {
            DVector::from_vec(vec![
                0.8 * (0.8 * x[0]).exp() + x[2],
                -2.0 * (2.0 * x[1]).sin(),
                x[0],
            ])
        },
    )
    .with_hessian(|x| {
        DMatrix::from_row_slice(
            3,
            3,
            &[
                0.64 * (0.8 * x[0]).exp(),
                0.0,
                1.0,
                0.0,
                -4.0 * (2.0 * x[1]).cos(),
                0.0,
                1.0,
                0.0,
                0.0,
            ],
        )
    })
}

#[test]
fn non_quadratic_reward_matches_monte_carlo() {
    let r = non_quadratic();
    let mean = [0.2, 0.3, -0.4];
    let cov = cov3() * 0.3;
    let exact = (0.8 * mean[0] + 0.32 * cov[(0, 0)]).exp()
        + (2.0 * mean[1]).cos() * (-2.0 * cov[(1, 1)]).exp()
        + mean[0] * mean[2]
        + cov[(0, 2)];
    let (mc, se, mc_var) = monte_carlo(&r, &mean, &cov, 2);
    let second = reward_moments(&r, &mean, &cov, ExpectationMethod::SecondOrder).unwrap();
    let auto = reward_moments(&r, &mean, &cov, ExpectationMethod::Auto).unwrap();
    let ut = reward_moments(&r, &mean, &cov, ExpectationMethod::unscented()).unwrap();
    let h = hessian_of(&r, &mean);
    let doubled = r.value(&mean) + (&h * &cov).trace();
    println!(
        "non-quadratic: exact {exact:.6}, MC {mc:.6} ± {se:.1e}, second order {:.6}, UT {:.6}, doubled {doubled:.6}; \
         var MC {mc_var:.5}, second order {:.5}, UT {:.5}",
        second.mean, ut.mean, second.var, ut.var
    );
    assert!((mc - exact).abs() < 4.0 * se, "MC sanity");
    assert_eq!(second, auto);
    assert!(
        (second.mean - mc).abs() < 4.0 * se,
        "second order {} vs MC {mc}",
        second.mean
    );
    assert!((ut.mean - mc).abs() < 4.0 * se, "UT {} vs MC {mc}", ut.mean);
    assert!(
        (doubled - mc).abs() > 20.0 * se,
        "the doubled term must be rejected"
    );
    assert!((second.var - mc_var).abs() < 0.05 * mc_var);
    assert!((ut.var - mc_var).abs() < 0.05 * mc_var);
    // Without an analytic Hessian (finite differences of the gradient) the same result.
    let no_h = FnReward::new(
        3,
        |x| (0.8 * x[0]).exp() + (2.0 * x[1]).cos() + x[0] * x[2],
        |x| {
            DVector::from_vec(vec![
                0.8 * (0.8 * x[0]).exp() + x[2],
                -2.0 * (2.0 * x[1]).sin(),
                x[0],
            ])
        },
    );
    let fd = reward_moments(&no_h, &mean, &cov, ExpectationMethod::SecondOrder).unwrap();
    assert!((fd.mean - second.mean).abs() < 1e-8 && (fd.var - second.var).abs() < 1e-8);
    assert!((&fd.grad_mean - &second.grad_mean).amax() < 1e-5);
}

#[test]
fn moment_gradients_match_finite_differences() {
    let r = non_quadratic();
    let q = QuadraticReward::target(vec![0.5, 0.0, 0.1], vec![100.0, 1.0, 3.0]).unwrap();
    let cov = cov3() * 0.5;
    let mean = [0.1, -0.2, 0.3];
    let methods = [
        ExpectationMethod::SecondOrder,
        ExpectationMethod::unscented(),
        ExpectationMethod::Unscented {
            alpha: 0.5,
            beta: 2.0,
            kappa: 1.0,
        },
    ];
    let rewards: [(&dyn Reward, &str); 2] = [(&r, "non-quadratic"), (&q, "quadratic")];
    for (rew, name) in rewards {
        for method in methods.iter().copied().chain([ExpectationMethod::Auto]) {
            let m = reward_moments(rew, &mean, &cov, method).unwrap();
            for i in 0..3 {
                let h = 1e-5;
                let mut p = mean;
                p[i] += h;
                let up = reward_moments(rew, &p, &cov, method).unwrap();
                p[i] -= 2.0 * h;
                let dn = reward_moments(rew, &p, &cov, method).unwrap();
                let gm = (up.mean - dn.mean) / (2.0 * h);
                let gv = (up.var - dn.var) / (2.0 * h);
                let gs = (up.std() - dn.std()) / (2.0 * h);
                let tol = |v: f64| 1e-5 * (1.0 + v.abs());
                assert!(
                    (gm - m.grad_mean[i]).abs() < tol(gm),
                    "{name} {method:?} mean {i}: {gm} vs {}",
                    m.grad_mean[i]
                );
                assert!(
                    (gv - m.grad_var[i]).abs() < tol(gv),
                    "{name} {method:?} var {i}: {gv} vs {}",
                    m.grad_var[i]
                );
                assert!(
                    (gs - m.grad_std()[i]).abs() < tol(gs),
                    "{name} {method:?} std {i}"
                );
            }
            // Σ-gradients: Σ ± h·(E_ij + E_ji)/2 moves each moment by ±h·G_ij.
            for i in 0..3 {
                for j in i..3 {
                    let h = 1e-6;
                    let moved = |sign: f64| {
                        let mut c = cov.clone();
                        let delta = if i == j { sign * h } else { 0.5 * sign * h };
                        c[(i, j)] += delta;
                        if i != j {
                            c[(j, i)] += delta;
                        }
                        reward_moments(rew, &mean, &c, method).unwrap()
                    };
                    let (up, dn) = (moved(1.0), moved(-1.0));
                    let cases = [
                        (
                            "mean",
                            (up.mean - dn.mean) / (2.0 * h),
                            m.cov_grad_mean[(i, j)],
                        ),
                        ("var", (up.var - dn.var) / (2.0 * h), m.cov_grad_var[(i, j)]),
                        (
                            "std",
                            (up.std() - dn.std()) / (2.0 * h),
                            m.cov_grad_std()[(i, j)],
                        ),
                    ];
                    for (what, fd, got) in cases {
                        assert!(
                            (fd - got).abs() < 1e-4 * (1.0 + fd.abs()),
                            "{name} {method:?} ∂{what}/∂Σ({i},{j}): {fd} vs {got}"
                        );
                    }
                    assert_eq!(m.cov_grad_mean[(i, j)], m.cov_grad_mean[(j, i)]);
                }
            }
        }
    }
}

#[test]
fn deterministic_state_gives_point_value() {
    let r = non_quadratic();
    let zero = DMatrix::zeros(3, 3);
    for method in [
        ExpectationMethod::SecondOrder,
        ExpectationMethod::unscented(),
        ExpectationMethod::Auto,
    ] {
        let m = reward_moments(&r, &[0.1, 0.2, 0.3], &zero, method).unwrap();
        assert_eq!(m.mean, r.value(&[0.1, 0.2, 0.3]));
        assert_eq!(m.var, 0.0);
    }
    assert!(reward_moments(&r, &[0.1, 0.2, 0.3], &cov3(), ExpectationMethod::ClosedForm).is_err());
    assert!(reward_moments(&r, &[0.1, f64::NAN, 0.3], &cov3(), ExpectationMethod::Auto).is_err());
}
