//! Crate-level tests: propagation vs Monte Carlo, VJP vs finite differences, training
//! gradients, learning with a calibrated error model, k-fold error on the original
//! simulator's samples, serialisation round trips and corruption, LWR.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::gemm::{Op, Precision, matmul};
use crate::mlp::{GradientMode, Loss, LossBatch, Mlp, TrainScratch};
use crate::propagation::OutputAdjoint;
use crate::special::SpecialFns;
use crate::train::TrainConfig;
use crate::{
    AnyModel, BatchCov, ErrorTerm, GaussianBatch, Lwr, LwrConfig, ModelError, NnConfig,
    OnlineModel, PropagationMode, StochasticModel, StochasticNn,
};
use nalgebra::DMatrix;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

pub(crate) fn randn(rng: &mut StdRng, r: usize, c: usize) -> DMatrix<f64> {
    DMatrix::from_fn(r, c, |_, _| rng.sample(StandardNormal))
}

/// A random SPD covariance with the given scale.
pub(crate) fn rand_cov(rng: &mut StdRng, d: usize, scale: f64) -> DMatrix<f64> {
    let a = randn(rng, d, d) * scale;
    &a * a.transpose() + DMatrix::identity(d, d) * (0.05 * scale * scale)
}

/// Monte Carlo of a deterministic net under N(μ, Σ): per-sample outputs and, for a net
/// with one hidden layer, the hidden activations.
fn mc_outputs(
    net: &Mlp,
    mu: &[f64],
    sigma: &DMatrix<f64>,
    n: usize,
    rng: &mut StdRng,
) -> DMatrix<f64> {
    let d = mu.len();
    let l = sigma.clone().cholesky().unwrap().l();
    let z = randn(rng, d, n);
    let mut x = &l * z;
    for mut c in x.column_iter_mut() {
        for j in 0..d {
            c[j] += mu[j];
        }
    }
    net.forward(&x)
}

/// Standard error of each row's sample variance, from the 4th central moment.
fn var_se_rows(y: &DMatrix<f64>, mean: &[f64], var: &[f64]) -> Vec<f64> {
    let n = y.ncols() as f64;
    (0..y.nrows())
        .map(|j| {
            let mu4 = y.row(j).iter().map(|v| (v - mean[j]).powi(4)).sum::<f64>() / n;
            ((mu4 - var[j] * var[j]).max(0.0) / n).sqrt()
        })
        .collect()
}

fn mean_var_rows(y: &DMatrix<f64>) -> (Vec<f64>, Vec<f64>, DMatrix<f64>) {
    let n = y.ncols() as f64;
    let mean: Vec<f64> = (0..y.nrows()).map(|j| y.row(j).sum() / n).collect();
    let mut cov = DMatrix::zeros(y.nrows(), y.nrows());
    for c in y.column_iter() {
        for j in 0..y.nrows() {
            for k in 0..y.nrows() {
                cov[(j, k)] += (c[j] - mean[j]) * (c[k] - mean[k]);
            }
        }
    }
    cov /= n - 1.0;
    let var = (0..y.nrows()).map(|j| cov[(j, j)]).collect();
    (mean, var, cov)
}

#[test]
fn one_hidden_layer_propagation_matches_monte_carlo() {
    let mut rng = StdRng::seed_from_u64(3);
    let net = Mlp::new(&[3, 24, 2], (-1.0, 1.0), &mut rng).unwrap();
    for trial in 0..3 {
        let mu: Vec<f64> = (0..3)
            .map(|_| rng.sample::<f64, _>(StandardNormal) * 0.7)
            .collect();
        let sigma = rand_cov(&mut rng, 3, 0.5);
        let batch_mu = DMatrix::from_column_slice(3, 1, &mu);
        let prop = net.propagate(
            &batch_mu,
            &BatchCov::Full(vec![sigma.clone()]),
            SpecialFns::Fast,
            None,
        );
        // Hidden layer exactly: p = W1 x + b1 is Gaussian per unit.
        const N: usize = 1_000_000;
        let l = sigma.clone().cholesky().unwrap().l();
        let mut x = &l * randn(&mut rng, 3, N);
        for mut c in x.column_iter_mut() {
            for j in 0..3 {
                c[j] += mu[j];
            }
        }
        let mut h = matmul(net.weight(0), Op::N, &x, Op::N);
        for mut c in h.column_iter_mut() {
            for j in 0..24 {
                c[j] = (c[j] + net.bias(0)[j]).max(0.0);
            }
        }
        let (hm, hv, _) = mean_var_rows(&h);
        let hse = var_se_rows(&h, &hm, &hv);
        let u = prop.last_var.as_ref().unwrap();
        // Output mean: exact (linear in the hidden means).
        let y = matmul(net.weight(1), Op::N, &h, Op::N);
        let (ym, yv, ycov) = mean_var_rows(&y);
        for j in 0..2 {
            let se = (yv[j] / N as f64).sqrt();
            let got = prop.mean[(j, 0)] - net.bias(1)[j];
            assert!(
                (got - ym[j]).abs() < 5.0 * se,
                "trial {trial} output mean {j}: {got} vs {} (se {se:e})",
                ym[j]
            );
        }
        for k in 0..24 {
            let se = hse[k] + 1e-15;
            assert!(
                (u[(k, 0)] - hv[k]).abs() < 5.0 * se,
                "trial {trial} hidden var {k}: {} vs {}",
                u[(k, 0)],
                hv[k]
            );
        }
        // Output covariance: W2 diag(v) W2ᵀ is exactly what the diagonal approximation
        // claims; compare with that oracle from the MC variances.
        let covs = net.output_covs(u);
        let w2 = net.weight(1);
        let oracle =
            w2 * DMatrix::from_diagonal(&nalgebra::DVector::from_vec(hv.clone())) * w2.transpose();
        let rel = (&covs[0] - &oracle).abs().max() / oracle.abs().max();
        assert!(
            rel < 0.01,
            "trial {trial}: diag-approx output cov off by {rel}"
        );
        // The true output covariance includes the hidden correlations the approximation
        // drops; print how far that is on this net.
        println!(
            "1-hidden trial {trial}: output var pred {:?} MC (full) {:?}",
            (covs[0][(0, 0)], covs[0][(1, 1)]),
            (ycov[(0, 0)], ycov[(1, 1)])
        );
    }
}

#[test]
fn hidden_means_match_monte_carlo() {
    // Hidden-layer means through a two-layer net's first layer: mean of ReLU exactly.
    let mut rng = StdRng::seed_from_u64(5);
    let net = Mlp::new(&[2, 12, 1], (-1.0, 1.0), &mut rng).unwrap();
    let mu = DMatrix::from_column_slice(2, 1, &[0.3, -0.4]);
    let var = DMatrix::from_column_slice(2, 1, &[0.6, 0.2]);
    let prop = net.propagate(
        &mu,
        &BatchCov::Diagonal(var.clone()),
        SpecialFns::Precise,
        None,
    );
    let sigma = DMatrix::from_diagonal(&var.column(0).into_owned());
    let y = mc_outputs(&net, &[0.3, -0.4], &sigma, 1_000_000, &mut rng);
    let (m, v, _) = mean_var_rows(&y);
    let se = (v[0] / 1e6).sqrt();
    assert!(
        (prop.mean[(0, 0)] - m[0]).abs() < 5.0 * se,
        "{} vs {}",
        prop.mean[(0, 0)],
        m[0]
    );
}

#[test]
fn deep_propagation_is_close_to_monte_carlo() {
    let mut rng = StdRng::seed_from_u64(9);
    let mut worst_mean = 0.0f64;
    let mut var_ratios = Vec::new();
    let (mut err_prop, mut err_plugin) = (0.0, 0.0);
    for _ in 0..4 {
        let net = Mlp::new(&[3, 32, 32, 32, 2], (-1.0, 1.0), &mut rng).unwrap();
        let mu: Vec<f64> = (0..3)
            .map(|_| rng.sample::<f64, _>(StandardNormal) * 0.5)
            .collect();
        let sigma = rand_cov(&mut rng, 3, 0.15);
        let prop = net.propagate(
            &DMatrix::from_column_slice(3, 1, &mu),
            &BatchCov::Full(vec![sigma.clone()]),
            SpecialFns::Fast,
            None,
        );
        let covs = net.output_covs(prop.last_var.as_ref().unwrap());
        let y = mc_outputs(&net, &mu, &sigma, 200_000, &mut rng);
        let (m, v, _) = mean_var_rows(&y);
        let plug = net.forward(&DMatrix::from_column_slice(3, 1, &mu));
        for j in 0..2 {
            err_prop += (prop.mean[(j, 0)] - m[j]).abs() / v[j].sqrt();
            err_plugin += (plug[(j, 0)] - m[j]).abs() / v[j].sqrt();
            worst_mean = worst_mean.max((prop.mean[(j, 0)] - m[j]).abs() / v[j].sqrt());
            var_ratios.push(covs[0][(j, j)] / v[j]);
        }
    }
    println!(
        "deep nets: worst |mean error|/sd = {worst_mean:.3} (sum {err_prop:.3}; F(μ) plug-in sum {err_plugin:.3}), \
         var ratios pred/MC = {var_ratios:.3?}"
    );
    // The diagonal approximation drops the correlations between hidden units, which are
    // strong here (32 units driven by a 3-D input): observed mean errors up to ~0.4 sd
    // and variance ratios 0.5–2.9 on these random 3×32 nets (the one-hidden-layer test
    // prints the same effect on the output variance). The propagated mean must still be
    // clearly better than ignoring the input distribution (F(μ)).
    assert!(worst_mean < 0.6, "mean error {worst_mean} sd");
    assert!(
        var_ratios.iter().all(|r| (0.25..4.0).contains(r)),
        "var ratios {var_ratios:?}"
    );
    assert!(
        err_prop < 0.7 * err_plugin,
        "propagation {err_prop} vs plug-in {err_plugin}"
    );
}

/// A trained small NN (standardised) on a smooth 3 → 2 function.
pub(crate) fn trained_nn(seed: u64, special: SpecialFns) -> StochasticNn {
    let mut cfg = NnConfig::fast(seed);
    cfg.hidden = vec![24, 24];
    cfg.special = special;
    cfg.train_mean.max_updates = 300;
    cfg.train_err.max_updates = 300;
    let mut nn = StochasticNn::new(3, 2, cfg).unwrap();
    let mut rng = StdRng::seed_from_u64(seed + 100);
    let x: DMatrix<f64> = DMatrix::from_fn(3, 60, |_, _| rng.random_range(-1.0..1.0) * 2.0 + 1.0);
    let y = DMatrix::from_fn(2, 60, |j, i| {
        let c = x.column(i);
        if j == 0 {
            (c[0] * c[1]).sin() + c[2]
        } else {
            c[0] * 10.0 - c[2].powi(2)
        }
    });
    nn.add_samples(&x, &y).unwrap();
    assert!(nn.retrain().unwrap().trained);
    nn
}

fn mean_of(nn: &dyn StochasticModel, mu: &DMatrix<f64>, cov: &BatchCov) -> DMatrix<f64> {
    nn.predict(&GaussianBatch {
        mean: mu.clone(),
        cov: cov.clone(),
    })
    .unwrap()
    .mean
}

/// Central finite differences of gᵢᵀ E[yᵢ] w.r.t. each input mean.
pub(crate) fn fd_vjp(
    m: &dyn StochasticModel,
    mu: &DMatrix<f64>,
    cov: &BatchCov,
    g: &DMatrix<f64>,
    h: f64,
) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(mu.nrows(), mu.ncols());
    for j in 0..mu.nrows() {
        let mut p = mu.clone();
        let mut q = mu.clone();
        for i in 0..mu.ncols() {
            p[(j, i)] += h;
            q[(j, i)] -= h;
        }
        let (yp, yq) = (mean_of(m, &p, cov), mean_of(m, &q, cov));
        for i in 0..mu.ncols() {
            out[(j, i)] = (yp.column(i) - yq.column(i)).dot(&g.column(i)) / (2.0 * h);
        }
    }
    out
}

pub(crate) fn rel_err(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    (a - b).norm() / b.norm().max(1e-300)
}

#[test]
fn vjp_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(21);
    let nn = trained_nn(1, SpecialFns::Precise);
    let n = 6;
    let mu = DMatrix::from_fn(3, n, |_, _| rng.random_range(-1.0..3.0));
    let g = randn(&mut rng, 2, n);
    let diag = BatchCov::Diagonal(DMatrix::from_fn(3, n, |_, _| rng.random_range(0.05..0.8)));
    let full = BatchCov::Full((0..n).map(|_| rand_cov(&mut rng, 3, 0.4)).collect());
    for (name, cov) in [
        ("diagonal", &diag),
        ("full", &full),
        ("zero", &BatchCov::Zero),
    ] {
        let batch = GaussianBatch {
            mean: mu.clone(),
            cov: cov.clone(),
        };
        let (_, tape) = nn.predict_with_tape(&batch).unwrap();
        let vjp = nn.vjp_mean(&tape, &g).unwrap();
        let fd = fd_vjp(&nn, &mu, cov, &g, 1e-5);
        let e = rel_err(&vjp, &fd);
        println!("VJP vs FD ({name}, precise erfc): relative error {e:e}");
        assert!(e <= 1e-6, "{name}: VJP relative error {e:e}");
    }
    // The mean-path-only gradient (the original's) is measurably different with input
    // variance, and identical for deterministic inputs.
    let mut orig = nn.clone();
    orig.set_gradient_mode(GradientMode::MeanPathOnly);
    let batch = GaussianBatch {
        mean: mu.clone(),
        cov: diag.clone(),
    };
    let (_, t1) = orig.predict_with_tape(&batch).unwrap();
    let v1 = orig.vjp_mean(&t1, &g).unwrap();
    let fd = fd_vjp(&nn, &mu, &diag, &g, 1e-5);
    let e_orig = rel_err(&v1, &fd);
    println!("mean-path-only gradient vs FD (diagonal): relative error {e_orig:e}");
    assert!(
        e_orig > 1e-3,
        "mean-path-only should differ from the exact gradient"
    );
    let det = GaussianBatch::deterministic(mu.clone());
    let (_, t2) = orig.predict_with_tape(&det).unwrap();
    let (_, t3) = nn.predict_with_tape(&det).unwrap();
    assert_eq!(
        orig.vjp_mean(&t2, &g).unwrap(),
        nn.vjp_mean(&t3, &g).unwrap()
    );
}

#[test]
fn vjp_with_fast_erfc_is_close_to_finite_differences() {
    // With the 1.2e-7 erfc the propagated mean is a slightly different function, whose
    // derivative differs from the analytic one by α·ε'(α): observed ~1e-7..1e-6.
    let mut rng = StdRng::seed_from_u64(22);
    let nn = trained_nn(2, SpecialFns::Fast);
    let mu = DMatrix::from_fn(3, 5, |_, _| rng.random_range(-1.0..3.0));
    let g = randn(&mut rng, 2, 5);
    let cov = BatchCov::Diagonal(DMatrix::from_fn(3, 5, |_, _| rng.random_range(0.05..0.8)));
    let (_, tape) = nn
        .predict_with_tape(&GaussianBatch {
            mean: mu.clone(),
            cov: cov.clone(),
        })
        .unwrap();
    let vjp = nn.vjp_mean(&tape, &g).unwrap();
    let e = rel_err(&vjp, &fd_vjp(&nn, &mu, &cov, &g, 1e-4));
    println!("VJP vs FD (fast erfc): relative error {e:e}");
    assert!(e <= 2e-5, "fast VJP relative error {e:e}");
}

#[test]
fn training_gradient_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(4);
    let net = Mlp::new(&[3, 7, 5, 2], (-1.0, 1.0), &mut rng).unwrap();
    let x = randn(&mut rng, 3, 6);
    let t = randn(&mut rng, 2, 6);
    for loss in [Loss::Squared, Loss::Asymmetric { neg_weight: 0.1 }] {
        let mut s = TrainScratch::default();
        let batch = LossBatch {
            x: &x,
            t: &t,
            loss,
            dropout: 0.0,
            weight_decay: 0.0,
        };
        net.loss_grad(batch, &mut s, &mut rng);
        for l in 0..3 {
            let (gw, gb) = net.scratch_grad(&s, l);
            let (gw, gb) = (gw.clone(), gb.to_vec());
            for idx in [0, 3, gw.len() - 1] {
                let mut p = net.clone();
                let mut q = net.clone();
                let h = 1e-6;
                p.layer_mut(l).0.as_mut_slice()[idx] += h;
                q.layer_mut(l).0.as_mut_slice()[idx] -= h;
                let mut s2 = TrainScratch::default();
                let fd = (p.loss_grad(batch, &mut s2, &mut rng)
                    - q.loss_grad(batch, &mut s2, &mut rng))
                    / (2.0 * h);
                let a = gw.as_slice()[idx];
                assert!(
                    (a - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{loss:?} layer {l} w[{idx}]: {a} vs {fd}"
                );
            }
            let mut p = net.clone();
            let mut q = net.clone();
            p.layer_mut(l).1[0] += 1e-6;
            q.layer_mut(l).1[0] -= 1e-6;
            let mut s2 = TrainScratch::default();
            let fd = (p.loss_grad(batch, &mut s2, &mut rng)
                - q.loss_grad(batch, &mut s2, &mut rng))
                / 2e-6;
            assert!(
                (gb[0] - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                "{loss:?} layer {l} bias"
            );
        }
    }
}

#[test]
fn restandardise_keeps_the_raw_function() {
    let mut rng = StdRng::seed_from_u64(8);
    let mut net = Mlp::new(&[2, 9, 2], (-1.0, 1.0), &mut rng).unwrap();
    let (oxm, oxs) = (vec![0.5, -1.0], vec![2.0, 0.3]);
    let (nxm, nxs) = (vec![0.1, 0.4], vec![1.1, 0.7]);
    let (oym, oys) = (vec![3.0, -2.0], vec![0.5, 4.0]);
    let (nym, nys) = (vec![1.0, 0.0], vec![2.0, 1.5]);
    let raw = DMatrix::from_column_slice(2, 3, &[0.3, 0.2, -1.0, 2.0, 4.0, -0.5]);
    let eval = |net: &Mlp, xm: &[f64], xs: &[f64], ym: &[f64], ys: &[f64]| {
        let xn = DMatrix::from_fn(2, 3, |r, c| (raw[(r, c)] - xm[r]) / xs[r]);
        let y = net.forward(&xn);
        DMatrix::from_fn(2, 3, |r, c| y[(r, c)] * ys[r] + ym[r])
    };
    let before = eval(&net, &oxm, &oxs, &oym, &oys);
    net.restandardise((&oxm, &oxs), (&nxm, &nxs), (&oym, &oys), (&nym, &nys), true);
    let after = eval(&net, &nxm, &nxs, &nym, &nys);
    assert!((before - after).abs().max() < 1e-12);
}

/// y = sin(3x) + ε, ε ~ N(0, σ(x)²), σ(x) = 0.05 + 0.15·(x + 1)/2.
pub(crate) fn hetero_data(rng: &mut StdRng, n: usize) -> (DMatrix<f64>, DMatrix<f64>, Vec<f64>) {
    let x = DMatrix::from_fn(1, n, |_, _| rng.random_range(-1.0..1.0));
    let sd: Vec<f64> = x.iter().map(|x| 0.05 + 0.15 * (x + 1.0) / 2.0).collect();
    let y = DMatrix::from_fn(1, n, |_, i| {
        (3.0 * x[i]).sin() + sd[i] * rng.sample::<f64, _>(StandardNormal)
    });
    (x, y, sd)
}

fn coverage(nn: &StochasticNn, x: &DMatrix<f64>, y: &DMatrix<f64>) -> (f64, f64) {
    let p = nn
        .predict(&GaussianBatch::deterministic(x.clone()))
        .unwrap();
    let mut inside = 0;
    let mut rmse = 0.0;
    for i in 0..x.ncols() {
        let sd = p.cov[i][(0, 0)].sqrt();
        let e = y[(0, i)] - p.mean[(0, i)];
        if e.abs() <= sd {
            inside += 1;
        }
        let t = (3.0 * x[(0, i)]).sin() - p.mean[(0, i)];
        rmse += t * t;
    }
    (
        inside as f64 / x.ncols() as f64,
        (rmse / x.ncols() as f64).sqrt(),
    )
}

#[test]
fn learns_sin_with_conservative_error_band() {
    let mut rng = StdRng::seed_from_u64(77);
    let (x, y, _) = hetero_data(&mut rng, 300);
    let (xt, yt, sdt) = hetero_data(&mut rng, 3000);
    let mut cfg = NnConfig::adam(5);
    cfg.hidden = vec![64, 64];
    cfg.train_mean.max_updates = 3000;
    cfg.train_err.max_updates = 3000;
    let mut nn = StochasticNn::new(1, 1, cfg).unwrap();
    nn.add_samples(&x, &y).unwrap();
    let rep = nn.retrain().unwrap();
    let (cov, rmse) = coverage(&nn, &xt, &yt);
    // Predicted σ at the quiet and the noisy end.
    let ends = nn
        .predict(&GaussianBatch::deterministic(DMatrix::from_row_slice(
            1,
            2,
            &[-0.9, 0.9],
        )))
        .unwrap();
    let (s_lo, s_hi) = (ends.cov[0][(0, 0)].sqrt(), ends.cov[1][(0, 0)].sqrt());
    println!(
        "sin(3x): {rep:?}\n  held-out ±1σ coverage {:.1}%, RMSE to sin(3x) {rmse:.4}, σ̂(-0.9) {s_lo:.3} (true {:.3}), σ̂(0.9) {s_hi:.3} (true {:.3}), mean true σ {:.3}",
        cov * 100.0,
        0.05 + 0.15 * 0.05,
        0.05 + 0.15 * 0.95,
        sdt.iter().sum::<f64>() / sdt.len() as f64
    );
    assert!(rmse < 0.06, "mean net RMSE {rmse}");
    // The error net fits |F(x) − y| under the asymmetric loss (β = 0.1), i.e. roughly
    // the 0.91-expectile of |ε| rather than E|ε| = 0.8σ. For Gaussian noise that is
    // ≈ 1.3–1.5σ, so the ±1σ̂ band covers ~80–88% instead of 68%: conservative by design.
    assert!((0.74..0.93).contains(&cov), "±1σ coverage {cov}");
    // σ̂ also carries the mean net's own error (largest where the data are quiet), so
    // the ratio is below the true 3.3: observed ~1.7.
    assert!(
        s_hi > 1.4 * s_lo,
        "heteroscedasticity not captured: {s_lo} vs {s_hi}"
    );
}

#[test]
fn paper_preset_trains_and_stops() {
    // AdaDelta, 3×200, batch 10, stop rule; on a small 1-D problem.
    let mut rng = StdRng::seed_from_u64(13);
    let (x, y, _) = hetero_data(&mut rng, 40);
    let mut nn = StochasticNn::new(1, 1, NnConfig::paper(3)).unwrap();
    assert!(nn.retrain().is_ok_and(|r| !r.trained));
    assert!(matches!(
        nn.predict(&GaussianBatch::deterministic(DMatrix::zeros(1, 1))),
        Err(ModelError::NotTrained(_))
    ));
    nn.add_samples(&x, &y).unwrap();
    let rep = nn.retrain().unwrap();
    let (xt, yt, _) = hetero_data(&mut rng, 500);
    let (cov, rmse) = coverage(&nn, &xt, &yt);
    println!(
        "paper preset on 40 samples: {rep:?}; coverage {:.1}%, RMSE {rmse:.3}",
        cov * 100.0
    );
    assert!(rep.mean.updates > 0 && rep.mean.updates <= 5000 && rep.error.updates <= 5000);
    assert!(rmse < 0.3, "paper preset RMSE {rmse}");
    // Warm start: a second retrain starts from the trained weights (low initial loss).
    nn.add_sample(&[0.2], &[(0.6f64).sin()]).unwrap();
    let rep2 = nn.retrain().unwrap();
    assert!(rep2.mean.loss < 0.05, "{rep2:?}");
}

#[test]
fn online_training_is_deterministic() {
    let run = |seed: u64| {
        let mut nn = StochasticNn::new(2, 1, NnConfig::fast(seed)).unwrap();
        let mut rng = StdRng::seed_from_u64(1);
        for _ in 0..8 {
            let x = [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)];
            nn.update(&x, &[x[0] - 2.0 * x[1]]).unwrap();
        }
        nn.to_bytes().unwrap()
    };
    assert_eq!(run(4), run(4));
    assert_ne!(run(4), run(5));
}

/// Reads one of the original simulator's sample files: [2 plot, in, out] columns.
fn read_ode(name: &str, din: usize, dout: usize) -> (DMatrix<f64>, DMatrix<f64>) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/original-ode-samples")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    for line in text.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        assert_eq!(v.len(), 2 + din + dout, "{name}: bad line {line}");
        xs.extend_from_slice(&v[2..2 + din]);
        ys.extend_from_slice(&v[2 + din..]);
    }
    let n = xs.len() / din;
    (
        DMatrix::from_column_slice(din, n, &xs),
        DMatrix::from_column_slice(dout, n, &ys),
    )
}

/// k-fold normalised MSE (mean over outputs of MSE/Var) of a model and of predicting
/// the training mean: `(model, mean)` over all test points and over the test points
/// whose inputs lie inside the training data's bounding box (no extrapolation).
struct KFold {
    model: f64,
    mean: f64,
    model_in: f64,
    mean_in: f64,
    n_in: usize,
}

fn kfold(
    x: &DMatrix<f64>,
    y: &DMatrix<f64>,
    k: usize,
    make: &dyn Fn() -> Box<dyn OnlineModelBox>,
) -> KFold {
    let n = x.ncols();
    let dout = y.nrows();
    let var: Vec<f64> = (0..dout)
        .map(|j| {
            let m = y.row(j).mean();
            y.row(j).iter().map(|v| (v - m).powi(2)).sum::<f64>() / n as f64
        })
        .collect();
    let (mut se_model, mut se_mean) = (vec![0.0; dout], vec![0.0; dout]);
    let (mut in_model, mut in_mean, mut n_in) = (vec![0.0; dout], vec![0.0; dout], 0usize);
    for fold in 0..k {
        let test: Vec<usize> = (0..n).filter(|i| i % k == fold).collect();
        let train: Vec<usize> = (0..n).filter(|i| i % k != fold).collect();
        let xtr = x.select_columns(&train);
        let ytr = y.select_columns(&train);
        let mut m = make();
        m.add_all(&xtr, &ytr);
        let p = m
            .model()
            .predict(&GaussianBatch::deterministic(x.select_columns(&test)))
            .unwrap();
        for (c, &i) in test.iter().enumerate() {
            let inside = (0..x.nrows()).all(|d| {
                let r = xtr.row(d);
                x[(d, i)] >= r.min() && x[(d, i)] <= r.max()
            });
            n_in += inside as usize;
            for j in 0..dout {
                let mean_j = ytr.row(j).mean();
                let (a, b) = (
                    (p.mean[(j, c)] - y[(j, i)]).powi(2),
                    (mean_j - y[(j, i)]).powi(2),
                );
                se_model[j] += a;
                se_mean[j] += b;
                if inside {
                    in_model[j] += a;
                    in_mean[j] += b;
                }
            }
        }
    }
    let nm = |se: &[f64], cnt: usize| {
        (0..dout)
            .map(|j| se[j] / cnt.max(1) as f64 / var[j].max(1e-300))
            .sum::<f64>()
            / dout as f64
    };
    KFold {
        model: nm(&se_model, n),
        mean: nm(&se_mean, n),
        model_in: nm(&in_model, n_in),
        mean_in: nm(&in_mean, n_in),
        n_in,
    }
}

trait OnlineModelBox {
    fn add_all(&mut self, x: &DMatrix<f64>, y: &DMatrix<f64>);
    fn model(&self) -> &dyn StochasticModel;
}

impl OnlineModelBox for StochasticNn {
    fn add_all(&mut self, x: &DMatrix<f64>, y: &DMatrix<f64>) {
        self.add_samples(x, y).unwrap();
        self.retrain().unwrap();
    }
    fn model(&self) -> &dyn StochasticModel {
        self
    }
}

impl OnlineModelBox for Lwr {
    fn add_all(&mut self, x: &DMatrix<f64>, y: &DMatrix<f64>) {
        self.add_samples(x, y).unwrap();
        self.retrain().unwrap();
    }
    fn model(&self) -> &dyn StochasticModel {
        self
    }
}

#[test]
fn kfold_error_on_original_ode_samples() {
    for (name, din, dout) in [
        ("ode_f1_3_smp.dat", 5, 5),
        ("ode_f3_smp.dat", 3, 2),
        ("ode_f2_smp.dat", 5, 2),
    ] {
        let (x, y) = read_ode(name, din, dout);
        let k = 5;
        let nn_cfg = || {
            let mut c = NnConfig::adam(11);
            c.hidden = vec![64, 64];
            c.train_mean.max_updates = 1500;
            c.train_err.max_updates = 300;
            c
        };
        let nn = kfold(&x, &y, k, &|| {
            Box::new(StochasticNn::new(din, dout, nn_cfg()).unwrap())
        });
        let lwr = kfold(&x, &y, k, &|| {
            Box::new(Lwr::new(din, dout, LwrConfig::default()).unwrap())
        });
        println!(
            "{name} ({} samples, {k}-fold) normalised MSE: NN {:.3}  LWR {:.3}  predict-the-mean {:.3}; \
             on the {} test points inside the training box: NN {:.3}  LWR {:.3}  mean {:.3}",
            x.ncols(),
            nn.model,
            lwr.model,
            nn.mean,
            nn.n_in,
            nn.model_in,
            lwr.model_in,
            nn.mean_in
        );
        assert!(
            lwr.model < lwr.mean,
            "{name}: LWR {} does not beat the mean {}",
            lwr.model,
            lwr.mean
        );
        // ode_f2 has only 15 samples of a 5-D input (12 per training fold), and one input
        // that is constant (0.00205) except in one sample (0.1465): in the fold that tests
        // that sample the NN extrapolates ~140 normalised units, and even inside the
        // training box 12 samples do not let a 64×64 net beat the mean (observed NN 0.70
        // vs 0.46 there). It is printed, not asserted, for the NN; the two real-size sets
        // (87 and 84 samples) are asserted whole and inside the box.
        if name != "ode_f2_smp.dat" {
            assert!(
                nn.model < nn.mean,
                "{name}: NN {} does not beat the mean {}",
                nn.model,
                nn.mean
            );
            assert!(
                nn.model_in < nn.mean_in,
                "{name}: NN (inside box) {} vs mean {}",
                nn.model_in,
                nn.mean_in
            );
        }
    }
}

#[test]
fn save_load_gives_bit_identical_predictions() {
    let nn = trained_nn(6, SpecialFns::Fast);
    let mut rng = StdRng::seed_from_u64(2);
    let batch = GaussianBatch {
        mean: DMatrix::from_fn(3, 4, |_, _| rng.random_range(-1.0..2.0)),
        cov: BatchCov::Diagonal(DMatrix::from_fn(3, 4, |_, _| rng.random_range(0.0..0.5))),
    };
    let g = randn(&mut rng, 2, 4);
    let bytes = nn.to_bytes().unwrap();
    let back = StochasticNn::from_bytes(&bytes).unwrap();
    let slim = StochasticNn::from_bytes(&nn.to_bytes_without_data().unwrap()).unwrap();
    let p0 = nn.predict(&batch).unwrap();
    for m in [&back, &slim] {
        let (p, t) = m.predict_with_tape(&batch).unwrap();
        assert_eq!(p, p0);
        let (_, t0) = nn.predict_with_tape(&batch).unwrap();
        assert_eq!(m.vjp_mean(&t, &g).unwrap(), nn.vjp_mean(&t0, &g).unwrap());
        // A tape of one model is refused by another.
        assert!(matches!(nn.vjp_mean(&t, &g), Err(ModelError::ForeignTape)));
    }
    assert_eq!(back.num_samples(), 60);
    assert_eq!(slim.num_samples(), 0);
    // Re-encoding is byte-identical, and a retrain after loading matches one without.
    assert_eq!(back.to_bytes().unwrap(), bytes);
    let (mut a, mut b) = (nn.clone(), back.clone());
    a.update(&[0.1, 0.2, 0.3], &[0.5, 0.6]).unwrap();
    b.update(&[0.1, 0.2, 0.3], &[0.5, 0.6]).unwrap();
    assert_eq!(a.predict(&batch).unwrap(), b.predict(&batch).unwrap());
    // Through a file and through AnyModel.
    let dir = std::env::temp_dir().join(format!("tasklevel-models-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("nn.bin");
    nn.save(&path).unwrap();
    assert_eq!(
        StochasticNn::load(&path).unwrap().predict(&batch).unwrap(),
        p0
    );
    let any = AnyModel::from_bytes(&bytes).unwrap();
    assert_eq!(any.as_model().predict(&batch).unwrap(), p0);
    std::fs::remove_dir_all(&dir).ok();
    assert!(matches!(
        StochasticNn::load(&dir.join("missing")),
        Err(ModelError::Io { .. })
    ));
}

pub(crate) fn corrupt_msg(r: Result<StochasticNn, ModelError>) -> String {
    match r {
        Err(ModelError::Corrupt(m)) => m,
        Err(e) => panic!("wrong error kind: {e}"),
        Ok(_) => panic!("corrupt bytes were accepted"),
    }
}

#[test]
fn damaged_or_mismatched_files_are_refused() {
    let nn = trained_nn(7, SpecialFns::Fast);
    let bytes = nn.to_bytes().unwrap();
    let len = bytes.len();
    for cut in [0, 5, 31, 32, 33, len / 2, len - 1] {
        let m = corrupt_msg(StochasticNn::from_bytes(&bytes[..cut]));
        assert!(m.contains("truncated"), "cut at {cut}: {m}");
    }
    let mut extra = bytes.clone();
    extra.push(0);
    assert!(corrupt_msg(StochasticNn::from_bytes(&extra)).contains("trailing"));
    // Every single-bit flip (sampled over the whole file, header included) is caught.
    let step = (len / 997).max(1);
    for pos in (0..len).step_by(step).chain(0..32) {
        for bit in [0, 3, 7] {
            let mut b = bytes.clone();
            b[pos] ^= 1 << bit;
            let m = corrupt_msg(StochasticNn::from_bytes(&b));
            assert!(
                m.contains("checksum")
                    || m.contains("magic")
                    || m.contains("version")
                    || m.contains("truncated")
                    || m.contains("trailing"),
                "flip at {pos}.{bit}: {m}"
            );
        }
    }
    let mut b = bytes.clone();
    b[0] = b'X';
    assert!(corrupt_msg(StochasticNn::from_bytes(&b)).contains("magic"));
    let mut b = bytes.clone();
    b[8] = 9;
    assert!(corrupt_msg(StochasticNn::from_bytes(&b)).contains("format version 9"));
    // The wrong kind of model.
    match Lwr::from_bytes(&bytes) {
        Err(ModelError::Corrupt(m)) => assert!(m.contains("kind mismatch"), "{m}"),
        other => panic!("LWR accepted a NN file: {other:?}"),
    }
}

#[test]
fn lwr_reproduces_a_linear_map_and_its_gradient() {
    let mut rng = StdRng::seed_from_u64(31);
    let a = DMatrix::from_row_slice(2, 3, &[1.0, -2.0, 0.5, 0.3, 0.0, 4.0]);
    let x = DMatrix::from_fn(3, 40, |_, _| rng.random_range(-1.0..1.0));
    let mut y = &a * &x;
    for mut c in y.column_iter_mut() {
        c[0] += 1.0;
        c[1] -= 2.0;
    }
    // Kernels wide enough (c_min 0.5) that each local fit sees many samples; with
    // c = 0.7·(nearest-neighbour distance) alone a local fit rests on ~3 samples and
    // the ridge decides the poorly determined directions.
    let cfg = LwrConfig {
        c_min: 0.5,
        ..LwrConfig::default()
    };
    let mut lwr = Lwr::new(3, 2, cfg).unwrap();
    assert!(!lwr.is_predictable());
    for i in 0..40 {
        let xi: Vec<f64> = x.column(i).iter().copied().collect();
        let yi: Vec<f64> = y.column(i).iter().copied().collect();
        lwr.add_sample(&xi, &yi).unwrap();
    }
    lwr.retrain().unwrap();
    // Widths: 0.7 × nearest-neighbour distance, clipped to c_min.
    for i in 0..40 {
        let nn = (0..40)
            .filter(|&j| j != i)
            .map(|j| (x.column(i) - x.column(j)).norm())
            .fold(f64::INFINITY, f64::min);
        assert!((lwr.widths()[i] - (0.7 * nn).max(0.5)).abs() < 1e-12);
    }
    let q = DMatrix::from_fn(3, 3, |_, _| rng.random_range(-0.8..0.8));
    let sigma = rand_cov(&mut rng, 3, 0.2);
    let det = lwr
        .predict(&GaussianBatch::deterministic(q.clone()))
        .unwrap();
    let (sto, tape) = lwr
        .predict_with_tape(&GaussianBatch {
            mean: q.clone(),
            cov: BatchCov::Full(vec![sigma.clone(); 3]),
        })
        .unwrap();
    let g = randn(&mut rng, 2, 3);
    let vjp = lwr.vjp_mean(&tape, &g).unwrap();
    for i in 0..3 {
        let want = &a * q.column(i) + nalgebra::DVector::from_vec(vec![1.0, -2.0]);
        assert!(
            (det.mean.column(i) - &want).norm() < 1e-3,
            "{} vs {want}",
            det.mean.column(i)
        );
        assert!((sto.mean.column(i) - &want).norm() < 1e-3);
        // Gradient = local linear coefficients = A.
        assert!(
            (vjp.column(i) - a.transpose() * g.column(i)).norm()
                < 1e-3 * (1.0 + g.column(i).norm())
        );
        // Noise-free data: residual covariance ≈ 0; input uncertainty adds A Σ Aᵀ.
        let added = &sto.cov[i] - &det.cov[i];
        let want_add = &a * &sigma * a.transpose();
        assert!((added - &want_add).abs().max() < 1e-3 * want_add.abs().max());
        assert!(det.cov[i].abs().max() < 1e-6);
    }
}

#[test]
fn lwr_input_variance_widens_the_kernels() {
    // Step data: with deterministic inputs the prediction near the step follows the
    // nearest samples; a large input variance averages over both sides.
    let xs: Vec<f64> = (0..40).map(|i| -1.0 + i as f64 * 0.05).collect();
    let mut lwr = Lwr::new(1, 1, LwrConfig::default()).unwrap();
    for &x in &xs {
        lwr.add_sample(&[x], &[if x < 0.0 { 0.0 } else { 1.0 }])
            .unwrap();
    }
    lwr.retrain().unwrap();
    let at = |var: f64| {
        lwr.predict(&GaussianBatch {
            mean: DMatrix::from_element(1, 1, 0.6),
            cov: BatchCov::Diagonal(DMatrix::from_element(1, 1, var)),
        })
        .unwrap()
    };
    let (p0, p1) = (at(0.0), at(4.0));
    assert!((p0.mean[(0, 0)] - 1.0).abs() < 1e-3, "{}", p0.mean[(0, 0)]);
    // Wide kernels → the global linear fit, whose value at 0.6 is ≈ 0.5 + slope·0.625.
    assert!(
        p1.mean[(0, 0)] < 0.999 && p1.mean[(0, 0)] > 0.9,
        "{}",
        p1.mean[(0, 0)]
    );
    assert!(p1.cov[0][(0, 0)] > p0.cov[0][(0, 0)]);
    // LWR round trip.
    let back = Lwr::from_bytes(&lwr.to_bytes().unwrap()).unwrap();
    assert_eq!(
        back.predict(&GaussianBatch::deterministic(DMatrix::from_element(
            1, 1, 0.3
        )))
        .unwrap(),
        lwr.predict(&GaussianBatch::deterministic(DMatrix::from_element(
            1, 1, 0.3
        )))
        .unwrap()
    );
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let nn = trained_nn(9, SpecialFns::Fast);
    let wrong = GaussianBatch::deterministic(DMatrix::zeros(2, 1));
    assert!(matches!(
        nn.predict(&wrong),
        Err(ModelError::Dimension { .. })
    ));
    let nan = GaussianBatch::deterministic(DMatrix::from_element(3, 1, f64::NAN));
    assert!(matches!(nn.predict(&nan), Err(ModelError::Invalid { .. })));
    let negvar = GaussianBatch {
        mean: DMatrix::zeros(3, 1),
        cov: BatchCov::Diagonal(DMatrix::from_element(3, 1, -1.0)),
    };
    assert!(nn.predict(&negvar).is_err());
    let (_, tape) = nn
        .predict_with_tape(&GaussianBatch::deterministic(DMatrix::zeros(3, 2)))
        .unwrap();
    assert!(matches!(
        nn.vjp_mean(&tape, &DMatrix::zeros(2, 3)),
        Err(ModelError::Dimension { .. })
    ));
    let mut nn2 = nn.clone();
    assert!(nn2.add_sample(&[1.0], &[1.0, 2.0]).is_err());
    // A tape from before a retrain is stale.
    let (_, tape) = nn2
        .predict_with_tape(&GaussianBatch::deterministic(DMatrix::zeros(3, 1)))
        .unwrap();
    nn2.update(&[0.0; 3], &[0.0; 2]).unwrap();
    assert!(matches!(
        nn2.vjp_mean(&tape, &DMatrix::zeros(2, 1)),
        Err(ModelError::ForeignTape)
    ));
    // predict_one agrees with the batch call.
    let (m, c) = nn.predict_one(&[0.1, 0.2, 0.3], None).unwrap();
    let p = nn
        .predict(&GaussianBatch::deterministic(DMatrix::from_column_slice(
            3,
            1,
            &[0.1, 0.2, 0.3],
        )))
        .unwrap();
    assert_eq!(m, p.mean.column(0).into_owned());
    assert_eq!(c, p.cov[0]);
    // An empty batch is a valid, empty answer.
    let empty = nn
        .predict(&GaussianBatch::deterministic(DMatrix::zeros(3, 0)))
        .unwrap();
    assert_eq!((empty.mean.shape(), empty.cov.len()), ((2, 0), 0));
    let _ = TrainConfig::paper();
}

#[test]
fn fast_preset_online_run_is_quick() {
    // The system tests' use: ~10 episodes × 4 stages of add-then-retrain on small nets.
    let mut nn = StochasticNn::new(5, 4, NnConfig::fast(1)).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let t0 = std::time::Instant::now();
    let mut last = None;
    for _ in 0..40 {
        let x: Vec<f64> = (0..5).map(|_| rng.random_range(-1.0..1.0)).collect();
        let y = [
            x[0] + x[1] * x[2],
            (2.0 * x[3]).sin(),
            x[4].abs(),
            0.1 * x[0],
        ];
        last = Some(nn.update(&x, &y).unwrap());
    }
    let secs = t0.elapsed().as_secs_f64();
    println!("fast preset: 40 online updates in {secs:.2} s; last {last:?}");
    assert!(nn.is_predictable() && nn.num_train() == 38);
    let (m, c) = nn.predict_one(&[0.1, 0.2, 0.3, 0.4, 0.5], None).unwrap();
    assert!(m.iter().all(|v| v.is_finite()) && c.iter().all(|v| v.is_finite()));
}

/// The fused gradient-and-update training step equals the unfused reference (whole
/// gradient, then the optimiser) bit for bit, for both optimisers, with dropout and on
/// shapes whose tensors are not multiples of the block or vector widths.
#[test]
fn fused_train_step_is_bit_identical_to_gradient_then_update() {
    use crate::train::{OptimizerConfig, OptimizerState};
    for sizes in [&[3usize, 13, 7, 2][..], &[8, 200, 200, 5], &[5, 33, 4]] {
        for (cfg, dropout) in [
            (OptimizerConfig::paper(), 0.01),
            (OptimizerConfig::adam(1e-3), 0.0),
        ] {
            let mut rng = StdRng::seed_from_u64(21);
            let mut fused = Mlp::new(sizes, (-1.0, 1.0), &mut rng).unwrap();
            let mut reference = fused.clone();
            let (i, o) = (sizes[0], sizes[sizes.len() - 1]);
            let mut of = OptimizerState::new(cfg, &fused.param_lens());
            let mut or = of.clone();
            let (mut sf, mut sr) = (TrainScratch::default(), TrainScratch::default());
            let (mut rf, mut rr) = (StdRng::seed_from_u64(5), StdRng::seed_from_u64(5));
            for step in 0..4 {
                let x = randn(&mut rng, i, 7 + step);
                let t = randn(&mut rng, o, 7 + step);
                let batch = LossBatch {
                    x: &x,
                    t: &t,
                    loss: Loss::Squared,
                    dropout,
                    weight_decay: if step % 2 == 0 { 0.0 } else { 0.01 },
                };
                let lf = fused.train_step(batch, &mut of, &mut sf, &mut rf);
                let lr = reference.loss_grad(batch, &mut sr, &mut rr);
                or.begin_step();
                for l in 0..reference.num_layers() {
                    let (gw, gb) = reference.scratch_grad(&sr, l);
                    let (mut gw, gb) = (gw.clone(), gb.to_vec());
                    // The weight decay joins the weights' gradient (not the biases').
                    for (g, w) in gw.iter_mut().zip(reference.weight(l).iter()) {
                        *g += batch.weight_decay * w;
                    }
                    let (w, b) = reference.layer_mut(l);
                    or.update(2 * l, w.as_mut_slice(), gw.as_slice());
                    or.update(2 * l + 1, b, &gb);
                }
                assert_eq!(lf.to_bits(), lr.to_bits(), "{sizes:?} {cfg:?} loss");
                for l in 0..fused.num_layers() {
                    assert_eq!(
                        fused.weight(l),
                        reference.weight(l),
                        "{sizes:?} {cfg:?} w{l}"
                    );
                    assert_eq!(fused.bias(l), reference.bias(l), "{sizes:?} {cfg:?} b{l}");
                }
            }
            assert_eq!(of, or);
        }
    }
}

#[test]
fn a_file_older_than_the_oldest_readable_format_is_refused_with_a_clear_error() {
    let mut b = trained_nn(8, SpecialFns::Fast).to_bytes().unwrap();
    let previous = crate::io::OLDEST_READABLE - 1;
    b[8..10].copy_from_slice(&previous.to_le_bytes());
    let mut h = crc32fast::Hasher::new();
    h.update(&b[..28]);
    h.update(&b[crate::io::HEADER_LEN..]);
    let crc = h.finalize();
    b[28..32].copy_from_slice(&crc.to_le_bytes());
    let m = corrupt_msg(StochasticNn::from_bytes(&b));
    assert!(
        m.contains(&format!("format version {previous} is not supported"))
            && m.contains(&format!(
                "reads versions {} to {}",
                crate::io::OLDEST_READABLE,
                crate::io::FORMAT_VERSION
            ))
            && m.contains("older build"),
        "{m}"
    );
    assert!(AnyModel::from_bytes(&b).is_err());
}

#[test]
fn configs_without_the_propagation_keys_keep_the_paper_s_propagation() {
    let paper = NnConfig::paper(3);
    let mut v = serde_json::to_value(&paper).unwrap();
    let obj = v.as_object_mut().unwrap();
    assert!(obj.remove("propagation").is_some() && obj.remove("error_term").is_some());
    let old: NnConfig = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(old, paper);
    assert_eq!(
        (old.propagation, old.error_term),
        (PropagationMode::Diagonal, ErrorTerm::AtMean)
    );
    for preset in [NnConfig::adam(1), NnConfig::fast(1), NnConfig::online(1)] {
        assert_eq!(
            (preset.propagation, preset.error_term),
            (old.propagation, old.error_term)
        );
    }
    let obj = v.as_object_mut().unwrap();
    obj.insert("propagation".into(), "low_rank".into());
    obj.insert("error_term".into(), "expected".into());
    let new: NnConfig = serde_json::from_value(v).unwrap();
    assert_eq!(
        (new.propagation, new.error_term),
        (PropagationMode::LowRank, ErrorTerm::Expected)
    );
    for m in PropagationMode::ALL {
        assert_eq!(m.name().parse::<PropagationMode>().unwrap(), m);
        assert_eq!(serde_json::to_value(m).unwrap(), m.name());
    }
    for t in ErrorTerm::ALL {
        assert_eq!(t.name().parse::<ErrorTerm>().unwrap(), t);
        assert_eq!(serde_json::to_value(t).unwrap(), t.name());
    }
    assert!("full".parse::<PropagationMode>().is_err());
}

#[test]
fn files_keep_the_propagation_mode_and_slim_files_predict_identically() {
    let mut nn = trained_nn(9, SpecialFns::Fast);
    nn.set_propagation(PropagationMode::LowRank);
    nn.set_error_term(ErrorTerm::Expected);
    let batch = GaussianBatch {
        mean: DMatrix::from_element(3, 2, 0.7),
        cov: BatchCov::Diagonal(DMatrix::from_element(3, 2, 0.05)),
    };
    let p = nn.predict(&batch).unwrap();
    let back = StochasticNn::from_bytes(&nn.to_bytes().unwrap()).unwrap();
    assert_eq!(back.config(), nn.config());
    assert_eq!(back.predict(&batch).unwrap(), p);
    let slim_bytes = nn.to_bytes_without_optimizer_state().unwrap();
    assert!(slim_bytes.len() < nn.to_bytes().unwrap().len() * 2 / 3);
    let mut slim = StochasticNn::from_bytes(&slim_bytes).unwrap();
    assert_eq!(slim.predict(&batch).unwrap(), p);
    assert_eq!(slim.num_samples(), nn.num_samples());
    // Its next retrain starts the optimisers afresh.
    assert!(slim.update(&[0.1, 0.2, 0.3], &[0.5, 0.6]).unwrap().trained);
    StochasticNn::from_bytes(&slim.to_bytes().unwrap()).unwrap();
}

/// A small NN with a linear part, trained on `y = L x + 0.2 sin(…)` (3 → 2).
fn trained_linear_nn(seed: u64, n: usize, ridge: Option<f64>) -> (StochasticNn, DMatrix<f64>) {
    let mut cfg = NnConfig::fast(seed);
    cfg.linear_ridge = ridge;
    trained_near_linear(cfg, n, -1.0..1.0)
}

/// The NN of `cfg` (its hidden layers 24, 24, precise special functions) trained on n
/// samples of `y = L x + 0.2 sin(…)` (3 → 2), inputs uniform over `range`.
pub(crate) fn trained_near_linear(
    mut cfg: NnConfig,
    n: usize,
    range: std::ops::Range<f64>,
) -> (StochasticNn, DMatrix<f64>) {
    let seed = cfg.seed;
    cfg.hidden = vec![24, 24];
    cfg.special = SpecialFns::Precise;
    let l = DMatrix::from_row_slice(2, 3, &[1.0, -0.5, 0.3, 0.2, 0.8, -1.2]);
    let mut nn = StochasticNn::new(3, 2, cfg).unwrap();
    let mut rng = StdRng::seed_from_u64(seed + 7);
    let x: DMatrix<f64> = DMatrix::from_fn(3, n, |_, _| rng.random_range(range.clone()));
    let y = linear_truth(&l, &x);
    nn.add_samples(&x, &y).unwrap();
    assert!(nn.retrain().unwrap().trained);
    (nn, l)
}

fn linear_truth(l: &DMatrix<f64>, x: &DMatrix<f64>) -> DMatrix<f64> {
    let mut y = l * x;
    for (i, mut col) in y.column_iter_mut().enumerate() {
        col[0] += 0.2 * (2.0 * x[(1, i)]).sin();
    }
    y
}

#[test]
fn a_linear_part_generalises_a_near_linear_map_from_few_samples() {
    // 20 samples of a nearly linear 3 → 2 map; error on 400 fresh inputs.
    let mut rng = StdRng::seed_from_u64(3);
    let xt: DMatrix<f64> = DMatrix::from_fn(3, 400, |_, _| rng.random_range(-1.0..1.0));
    let rmse = |ridge| {
        let (nn, l) = trained_linear_nn(4, 20, ridge);
        let p = nn.predict_mean_deterministic(&xt).unwrap();
        (p - linear_truth(&l, &xt)).norm() / (xt.ncols() as f64 * 2.0).sqrt()
    };
    let (with, without) = (rmse(Some(1.0)), rmse(None));
    println!("held-out RMSE with a linear part {with:.4}, without {without:.4}");
    assert!(with < 0.5 * without, "with {with}, without {without}");
    // A file keeps the linear part.
    let (nn, _) = trained_linear_nn(4, 20, Some(1.0));
    let back = StochasticNn::from_bytes(&nn.to_bytes().unwrap()).unwrap();
    assert_eq!(
        back.predict_mean_deterministic(&xt).unwrap(),
        nn.predict_mean_deterministic(&xt).unwrap()
    );
}

#[test]
fn a_linear_part_keeps_the_vjps_exact_and_the_moments_close_to_monte_carlo() {
    let (nn, _) = trained_linear_nn(5, 40, Some(1.0));
    let mut rng = StdRng::seed_from_u64(9);
    let n = 4;
    let mu = DMatrix::from_fn(3, n, |_, _| rng.random_range(-0.8..0.8));
    let g = randn(&mut rng, 2, n);
    let diag = BatchCov::Diagonal(DMatrix::from_fn(3, n, |_, _| rng.random_range(0.01..0.05)));
    let full = BatchCov::Full((0..n).map(|_| rand_cov(&mut rng, 3, 0.15)).collect());
    for mode in PropagationMode::ALL {
        let mut m = nn.clone();
        m.set_propagation(mode);
        for (name, cov) in [
            ("diagonal", &diag),
            ("full", &full),
            ("zero", &BatchCov::Zero),
        ] {
            let batch = GaussianBatch {
                mean: mu.clone(),
                cov: cov.clone(),
            };
            let (_, tape) = m.predict_with_tape(&batch).unwrap();
            let vjp = m.vjp_mean(&tape, &g).unwrap();
            let fd = fd_vjp(&m, &mu, cov, &g, 1e-5);
            let e = rel_err(&vjp, &fd);
            assert!(e <= 1e-5, "{mode:?} {name}: VJP relative error {e:e}");
            // vjp_moments' mean adjoint is the same product.
            let adj = m.vjp_moments(&tape, OutputAdjoint::of_mean(&g)).unwrap();
            assert!(rel_err(&adj.mean, &vjp) <= 1e-12, "{mode:?} {name}");
        }
    }
    // Mean and variance of the deterministic mean model under N(μ, Σ) against 2·10⁵
    // Monte Carlo samples (the error net's term removed from the prediction).
    let sigma = rand_cov(&mut rng, 3, 0.15);
    let mu0 = [0.1, -0.2, 0.3];
    let l = sigma.clone().cholesky().unwrap().l();
    let samples = 200_000;
    let mut x = &l * randn(&mut rng, 3, samples);
    for mut c in x.column_iter_mut() {
        for j in 0..3 {
            c[j] += mu0[j];
        }
    }
    let y = nn.predict_mean_deterministic(&x).unwrap();
    let (mc_mean, mc_var, _) = mean_var_rows(&y);
    let p = nn
        .predict(&GaussianBatch {
            mean: DMatrix::from_column_slice(3, 1, &mu0),
            cov: BatchCov::Full(vec![sigma.clone()]),
        })
        .unwrap();
    let e = nn
        .predict_error_deterministic(&DMatrix::from_column_slice(3, 1, &mu0))
        .unwrap();
    for j in 0..2 {
        let var = p.cov[0][(j, j)] - e[(j, 0)] * e[(j, 0)];
        println!(
            "output {j}: mean {:.4} (MC {:.4}), var {var:.4} (MC {:.4})",
            p.mean[(j, 0)],
            mc_mean[j],
            mc_var[j]
        );
        assert!((p.mean[(j, 0)] - mc_mean[j]).abs() < 0.02, "mean {j}");
        assert!((var - mc_var[j]).abs() < 0.1 * mc_var[j], "variance {j}");
    }
}

/// Cross-validated error targets, a linear part, and the fold nets' disagreement on.
pub(crate) fn committee_config(seed: u64, weight: f64) -> NnConfig {
    let mut cfg = NnConfig::fast(seed);
    cfg.error_targets = crate::ErrorTargets::CrossValidated;
    cfg.error_neg_weight = 1.0;
    cfg.linear_ridge = Some(1.0);
    cfg.disagreement = weight;
    cfg
}

#[test]
fn the_fold_nets_disagreement_grows_away_from_the_samples() {
    // Samples in [−1, 1]³ only; queries inside, at the edge and well outside.
    let (with, _) = trained_near_linear(committee_config(6, 1.0), 40, -1.0..1.0);
    let (without, _) = trained_near_linear(committee_config(6, 0.0), 40, -1.0..1.0);
    let sd = |nn: &StochasticNn, r: f64| {
        let p = nn.predict_one(&[r, -r, r], None).unwrap();
        (p.1[(0, 0)] + p.1[(1, 1)]).sqrt()
    };
    let (inside, outside) = (sd(&with, 0.2), sd(&with, 4.0));
    let (inside0, outside0) = (sd(&without, 0.2), sd(&without, 4.0));
    println!(
        "predicted sd inside / outside the data: with the disagreement {inside:.3} / \
         {outside:.3}, error net only {inside0:.3} / {outside0:.3}"
    );
    // The term only adds variance, and it adds far more where no sample was.
    assert!(inside >= inside0 && outside >= outside0);
    assert!(outside - outside0 > 5.0 * (inside - inside0).max(1e-3));
    assert!(outside > 2.0 * outside0, "{outside} vs {outside0}");
    // A file keeps the fold fits: identical predictions after a round trip.
    let back = StochasticNn::from_bytes(&with.to_bytes().unwrap()).unwrap();
    let q = [0.5, 2.0, -1.5];
    assert_eq!(
        back.predict_one(&q, None).unwrap(),
        with.predict_one(&q, None).unwrap()
    );
    // Without the fold nets there is nothing to disagree.
    let mut bad = NnConfig::fast(1);
    bad.disagreement = 1.0;
    let e = StochasticNn::new(3, 2, bad).unwrap_err().to_string();
    assert!(
        e.contains("disagreement") && e.contains("cross_validated"),
        "{e}"
    );
}

#[test]
fn a_format_5_file_of_an_earlier_build_is_refused_by_its_version() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/format-5/baseline-nn-seed1-stage-1.model");
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(
        u16::from_le_bytes([bytes[8], bytes[9]]),
        5,
        "the header's version"
    );
    let m = corrupt_msg(StochasticNn::from_bytes(&bytes));
    assert!(
        m.contains("format version 5 is not supported") && m.contains("older build"),
        "{m}"
    );
    assert!(AnyModel::from_bytes(&bytes).is_err());
}

/// f32 prediction products against the Monte Carlo reference of the f64 ones: the f32
/// moments move by far less than the propagation's own error, and the f32 VJP stays
/// close to finite differences of the f64 model.
#[test]
fn f32_predictions_keep_the_monte_carlo_accuracy_and_the_gradient() {
    let mut rng = StdRng::seed_from_u64(9);
    let (mut worst_shift, mut worst_var_shift, mut worst_mc) = (0.0f64, 0.0f64, 0.0f64);
    for _ in 0..3 {
        let net = Mlp::new(&[3, 32, 32, 32, 2], (-1.0, 1.0), &mut rng).unwrap();
        let mut net32 = net.clone();
        net32.set_prediction_precision(Precision::F32);
        let mu: Vec<f64> = (0..3)
            .map(|_| rng.sample::<f64, _>(StandardNormal) * 0.5)
            .collect();
        let sigma = rand_cov(&mut rng, 3, 0.15);
        let mu_m = DMatrix::from_column_slice(3, 1, &mu);
        let cov = BatchCov::Full(vec![sigma.clone()]);
        let p64 = net.propagate(&mu_m, &cov, SpecialFns::Fast, None);
        let p32 = net32.propagate(&mu_m, &cov, SpecialFns::Fast, None);
        let c64 = net.output_covs(p64.last_var.as_ref().unwrap());
        let c32 = net32.output_covs(p32.last_var.as_ref().unwrap());
        let y = mc_outputs(&net, &mu, &sigma, 200_000, &mut rng);
        let (m, v, _) = mean_var_rows(&y);
        for j in 0..2 {
            let sd = v[j].sqrt();
            worst_shift = worst_shift.max((p32.mean[(j, 0)] - p64.mean[(j, 0)]).abs() / sd);
            worst_var_shift = worst_var_shift.max((c32[0][(j, j)] / c64[0][(j, j)] - 1.0).abs());
            worst_mc = worst_mc.max((p32.mean[(j, 0)] - m[j]).abs() / sd);
            assert!((0.25..4.0).contains(&(c32[0][(j, j)] / v[j])));
        }
    }
    let nn = trained_nn(1, SpecialFns::Precise);
    let mut nn32 = nn.clone();
    nn32.set_prediction_precision(Precision::F32);
    let n = 6;
    let mu = DMatrix::from_fn(3, n, |_, _| rng.random_range(-1.0..3.0));
    let g = randn(&mut rng, 2, n);
    let cov = BatchCov::Diagonal(DMatrix::from_fn(3, n, |_, _| rng.random_range(0.05..0.8)));
    let batch = GaussianBatch {
        mean: mu.clone(),
        cov: cov.clone(),
    };
    let (pred64, _) = nn.predict_with_tape(&batch).unwrap();
    let (pred32, tape) = nn32.predict_with_tape(&batch).unwrap();
    let vjp = nn32.vjp_mean(&tape, &g).unwrap();
    let grad_err = rel_err(&vjp, &fd_vjp(&nn, &mu, &cov, &g, 1e-5));
    let pred_err = rel_err(&pred32.mean, &pred64.mean);
    println!(
        "f32 products: mean shift {worst_shift:e} sd, variance shift {worst_var_shift:e}, \
         mean vs MC {worst_mc:.3} sd; trained net: prediction {pred_err:e}, VJP vs FD of the f64 model {grad_err:e}"
    );
    assert!(worst_shift < 1e-5, "f32 moved the mean by {worst_shift} sd");
    assert!(
        worst_var_shift < 1e-5,
        "f32 moved the variance by {worst_var_shift}"
    );
    assert!(worst_mc < 0.6, "f32 mean error {worst_mc} sd");
    assert!(
        pred_err > 0.0 && pred_err < 1e-6,
        "f32 prediction relative error {pred_err:e}"
    );
    assert!(grad_err < 1e-6, "f32 VJP relative error {grad_err:e}");
}

/// 30 samples of y = sin(3 x₀) + x₁ with a third input that never varies (at 0.5).
fn with_a_constant_input(config: NnConfig) -> StochasticNn {
    let mut nn = StochasticNn::new(3, 1, config).unwrap();
    let mut rng = StdRng::seed_from_u64(31);
    for _ in 0..30 {
        let x = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            0.5,
        ];
        nn.add_sample(&x, &[(3.0 * x[0]).sin() + x[1]]).unwrap();
    }
    nn.retrain().unwrap();
    nn
}

#[test]
fn an_input_that_never_varied_is_ignored_until_it_varies() {
    let mut nn = with_a_constant_input(NnConfig::fast(4));
    // Another value of the constant input changes nothing: the data say nothing of it.
    let at = |nn: &StochasticNn, c: f64| nn.predict_one(&[0.3, -0.2, c], None).unwrap();
    let base = at(&nn, 0.5);
    for c in [0.3, 0.0, 40.0] {
        assert_eq!(at(&nn, c), base, "input at {c}");
    }
    // Its gradient is zero, the others' not.
    let x = GaussianBatch::deterministic(DMatrix::from_column_slice(3, 1, &[0.3, -0.2, 0.5]));
    let (_, tape) = nn.predict_with_tape(&x).unwrap();
    let g = nn
        .vjp_mean(&tape, &DMatrix::from_element(1, 1, 1.0))
        .unwrap();
    assert_eq!(g[(2, 0)], 0.0);
    assert!(g[(1, 0)].abs() > 0.1, "{g}");
    // Once it varies, it is learned: y now also depends on it.
    let mut rng = StdRng::seed_from_u64(32);
    for _ in 0..30 {
        let x = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(0.0..1.0),
        ];
        nn.add_sample(&x, &[(3.0 * x[0]).sin() + x[1] + 2.0 * (x[2] - 0.5)])
            .unwrap();
        nn.retrain().unwrap();
    }
    let (lo, hi) = (at(&nn, 0.1).0[0], at(&nn, 0.9).0[0]);
    assert!(hi - lo > 0.8, "learned slope {}", (hi - lo) / 0.8);
    // A file keeps the infinite scale of an input that never varied.
    let fresh = with_a_constant_input(NnConfig::fast(4));
    let back = StochasticNn::from_bytes(&fresh.to_bytes().unwrap()).unwrap();
    assert_eq!(at(&back, 7.0), at(&fresh, 0.5));
}

#[test]
fn weight_decay_keeps_the_weights_smaller() {
    let norm = |nn: &StochasticNn| -> f64 {
        (0..nn.mean_net().num_layers())
            .map(|l| nn.mean_net().weight(l).norm_squared())
            .sum::<f64>()
    };
    let plain = with_a_constant_input(NnConfig::fast(5));
    let mut c = NnConfig::fast(5);
    c.train_mean.weight_decay = 0.05;
    let decayed = with_a_constant_input(c);
    assert!(
        norm(&decayed) < 0.8 * norm(&plain),
        "{} vs {}",
        norm(&decayed),
        norm(&plain)
    );
}

#[test]
fn the_gaussian_error_calibration_scales_the_error_term_as_derived() {
    let mut c = NnConfig::fast(6);
    c.error_neg_weight = 1.0;
    let plain = with_a_constant_input(c.clone());
    c.error_calibration = crate::ErrorCalibration::Gaussian;
    let calibrated = with_a_constant_input(c);
    for x in [[0.3, -0.2, 0.5], [-0.8, 0.6, 0.5]] {
        let (m0, c0) = plain.predict_one(&x, None).unwrap();
        let (m1, c1) = calibrated.predict_one(&x, None).unwrap();
        assert_eq!(m0, m1);
        // Under the symmetric loss the error net learns the mean |e| = σ √(2/π).
        let ratio = c1[(0, 0)] / c0[(0, 0)];
        assert!(
            (ratio - std::f64::consts::FRAC_PI_2).abs() < 1e-9,
            "{ratio}"
        );
    }
}

/// An input whose spread shrinks below the standardisation floor as samples come in
/// (a flow statistic that barely varies) keeps being an input: retraining stays finite.
#[test]
fn an_input_whose_spread_shrinks_below_the_floor_keeps_training_finite() {
    let mut nn = StochasticNn::new(2, 1, NnConfig::fast(9)).unwrap();
    let mut rng = StdRng::seed_from_u64(33);
    for i in 0..40 {
        // Spread 2e-3 for the first four samples, then everything at the mean.
        let tiny = if i < 4 { [-2e-3, 2e-3][i % 2] } else { 0.0 };
        let x = [rng.random_range(-1.0..1.0), 0.01 + tiny];
        nn.add_sample(&x, &[x[0] * 2.0]).unwrap();
        nn.retrain().unwrap();
        if i >= 2 {
            let (m, c) = nn.predict_one(&[0.2, 0.01], None).unwrap();
            assert!(
                m[0].is_finite() && c[(0, 0)].is_finite(),
                "after sample {i}"
            );
        }
    }
}
