//! What the error net ΔF is trained on: the paper's in-sample residuals of the freshly
//! trained mean net, out-of-sample (prequential) residuals recorded as samples arrive,
//! or cross-validated residuals of fold nets that never saw the sample.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Targets of the error net at each training sample i.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorTargets {
    /// |F(x_i) − y_i| with the mean net just trained on all samples, i among them (the
    /// paper). A mean net that interpolates its few samples makes these near zero, so
    /// ΔF reports small errors exactly where data are thin.
    #[default]
    InSample,
    /// |F_before(x_i) − y_i| with F_before the mean net as it was just before sample i
    /// was added: the error of a prediction at a point the net had not seen. Samples
    /// that arrive before the first training get the leave-one-out residual of the
    /// constant predictor (the mean of the other samples) at that first training.
    Prequential,
    /// The mean of the in-sample and the prequential residual: an early, poor model's
    /// prequential residual stays in the target set for ever, the in-sample half follows
    /// the current model.
    Blend,
    /// |F_j(x_i) − y_i| with F_j one of [`FOLDS`] fold nets of the mean net's shape,
    /// fold j trained (warm started at every retrain, like the mean net) on every sample
    /// whose index is not ≡ j modulo [`FOLDS`]: the out-of-sample error of the current
    /// state of knowledge, refreshed at every retrain (a prequential residual stays the
    /// error of the model that was). Costs [`FOLDS`] more mean-net trainings per retrain.
    CrossValidated,
}

/// Number of fold nets of [`ErrorTargets::CrossValidated`].
pub const FOLDS: usize = 4;

impl ErrorTargets {
    /// Every mode, in the order of their names in configs.
    pub const ALL: [Self; 4] = [
        Self::InSample,
        Self::Prequential,
        Self::Blend,
        Self::CrossValidated,
    ];

    /// Name as used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::InSample => "in_sample",
            Self::Prequential => "prequential",
            Self::Blend => "blend",
            Self::CrossValidated => "cross_validated",
        }
    }
}

named_enum_parsing!(ErrorTargets, "error targets");

/// How the error net's output becomes a predicted standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCalibration {
    /// ΔF itself is the standard deviation (the paper).
    #[default]
    None,
    /// ΔF is what the error loss makes of |residual|, which for Gaussian residuals is
    /// a fixed multiple of σ: the mean |e| = σ·√(2/π) under the symmetric loss (β = 1),
    /// an expectile of |e| above σ under the paper's β = 0.1. The predicted standard
    /// deviation is ΔF divided by that multiple, so that ±1σ covers 68 % of Gaussian
    /// residuals whatever β is.
    Gaussian,
}

impl ErrorCalibration {
    /// Every mode, in the order of their names in configs.
    pub const ALL: [Self; 2] = [Self::None, Self::Gaussian];

    /// Name as used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Gaussian => "gaussian",
        }
    }

    /// The factor on ΔF² that gives the predicted variance, for the error loss with
    /// weight `beta` on over-predictions.
    pub fn variance_factor(self, beta: f64) -> f64 {
        match self {
            Self::None => 1.0,
            Self::Gaussian => {
                let m = abs_normal_expectile(beta);
                1.0 / (m * m)
            }
        }
    }
}

named_enum_parsing!(ErrorCalibration, "error calibration");

/// The minimiser m of E[max(0, Y − m)² + β·min(0, Y − m)²] for Y = |Z|, Z ~ N(0, 1):
/// the expectile with E[(Y − m)⁺] = β·E[(m − Y)⁺] (β = 1: the mean √(2/π)).
pub(crate) fn abs_normal_expectile(beta: f64) -> f64 {
    let phi = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let upper_tail = |x: f64| 0.5 * libm::erfc(x / std::f64::consts::SQRT_2);
    let mean = (2.0 / std::f64::consts::PI).sqrt();
    // E[(Y − m)⁺] = 2(φ(m) − m·Q(m)); E[(m − Y)⁺] = m − E[Y] + E[(Y − m)⁺].
    let gap = |m: f64| {
        let above = 2.0 * (phi(m) - m * upper_tail(m));
        above - beta.max(1e-9) * (m - mean + above)
    };
    let (mut lo, mut hi) = (0.0, 20.0);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if gap(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Fills the residuals of samples that had no trained mean net to predict them (NaN,
/// raw units, `out × N` column-major like `data_y`) with the leave-one-out residual of
/// the constant predictor |y_i − mean_{j≠i} y_j| over those samples. A single one gets
/// `in_sample` (its residual under the first trained net, raw units).
pub(crate) fn fill_unpredicted(
    resid: &mut [f64],
    data_y: &[f64],
    out_dim: usize,
    in_sample: &[f64],
) {
    let cols: Vec<usize> = (0..resid.len() / out_dim.max(1))
        .filter(|&i| resid[i * out_dim].is_nan())
        .collect();
    let k = cols.len();
    for j in 0..out_dim {
        let sum: f64 = cols.iter().map(|&i| data_y[i * out_dim + j]).sum();
        for &i in &cols {
            let at = i * out_dim + j;
            resid[at] = if k >= 2 {
                (data_y[at] - (sum - data_y[at]) / (k - 1) as f64).abs()
            } else {
                in_sample[at]
            };
        }
    }
}

/// The error net's targets (normalised units) from the in-sample residuals and the
/// recorded prequential ones (both normalised, same shape).
pub(crate) fn targets(
    mode: ErrorTargets,
    in_sample: DMatrix<f64>,
    prequential: &DMatrix<f64>,
) -> DMatrix<f64> {
    match mode {
        ErrorTargets::InSample => in_sample,
        ErrorTargets::Prequential => prequential.clone(),
        ErrorTargets::Blend => (in_sample + prequential) * 0.5,
        // The caller computes the fold residuals itself (they need the fold nets).
        ErrorTargets::CrossValidated => in_sample,
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;
    use crate::tests::hetero_data;
    use crate::{Coverage, GaussianBatch, NnConfig, OnlineModel, StochasticModel, StochasticNn};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_gaussian_calibration_inverts_what_the_error_loss_learns_of_gaussian_residuals() {
        // The symmetric loss learns the mean |e| = σ√(2/π).
        let m = abs_normal_expectile(1.0);
        assert!(
            (m - (2.0 / std::f64::consts::PI).sqrt()).abs() < 1e-9,
            "{m}"
        );
        assert!(
            (ErrorCalibration::Gaussian.variance_factor(1.0) - std::f64::consts::PI / 2.0).abs()
                < 1e-9
        );
        assert_eq!(ErrorCalibration::None.variance_factor(0.1), 1.0);
        // The expectile against a Monte Carlo minimisation of the asymmetric loss.
        let mut rng = StdRng::seed_from_u64(7);
        let ys: Vec<f64> = (0..200_000)
            .map(|_| {
                let (u1, u2): (f64, f64) = (rng.random(), rng.random());
                ((-2.0 * (1.0 - u1).ln()).sqrt() * (std::f64::consts::TAU * u2).cos()).abs()
            })
            .collect();
        for beta in [0.1, 0.5, 2.0] {
            let loss = |m: f64| {
                ys.iter()
                    .map(|y| {
                        let d = y - m;
                        if d > 0.0 { d * d } else { beta * d * d }
                    })
                    .sum::<f64>()
            };
            let e = abs_normal_expectile(beta);
            assert!(
                loss(e) <= loss(e + 0.01) && loss(e) <= loss(e - 0.01),
                "beta {beta}"
            );
        }
        assert!(
            abs_normal_expectile(0.1) > 1.0,
            "β = 0.1 learns more than σ"
        );
    }

    #[test]
    fn names_round_trip_and_unknown_names_are_refused() {
        for m in ErrorTargets::ALL {
            assert_eq!(m.name().parse::<ErrorTargets>().ok(), Some(m));
        }
        let e = "kfold".parse::<ErrorTargets>().expect_err("unknown");
        assert!(e.to_string().contains("prequential"), "{e}");
    }

    #[test]
    fn unpredicted_samples_get_leave_one_out_residuals_of_the_mean() {
        // 2 outputs, 4 samples; sample 1 was predicted (3.0, 4.0), the others not.
        let y = [1.0, 10.0, 5.0, 5.0, 2.0, 20.0, 3.0, 30.0];
        let mut r = [
            f64::NAN,
            f64::NAN,
            3.0,
            4.0,
            f64::NAN,
            f64::NAN,
            f64::NAN,
            f64::NAN,
        ];
        fill_unpredicted(&mut r, &y, 2, &[0.0; 8]);
        // output 0 over samples 0, 2, 3 (values 1, 2, 3): |1 − 2.5|, |2 − 2|, |3 − 1.5|
        assert_eq!([r[0], r[4], r[6]], [1.5, 0.0, 1.5]);
        assert_eq!([r[1], r[5], r[7]], [15.0, 0.0, 15.0]);
        assert_eq!([r[2], r[3]], [3.0, 4.0]);
        let mut one = [f64::NAN];
        fill_unpredicted(&mut one, &[7.0], 1, &[0.25]);
        assert_eq!(one, [0.25]);
    }

    /// Calibration of one online run on `hetero_data`.
    struct OnlineRun {
        /// Of each prediction made before its sample joined (from the first training on).
        prequential: Coverage,
        /// Of the final model on 2000 held-out points.
        held_out: Coverage,
        /// Final model's held-out RMSE to sin(3x).
        rmse: f64,
    }

    /// Learns `hetero_data` online (add one sample, retrain on all, as the learner does).
    fn online_hetero_run(cfg: NnConfig, samples: usize, data_seed: u64) -> OnlineRun {
        let mut rng = StdRng::seed_from_u64(data_seed);
        let (x, y, _) = hetero_data(&mut rng, samples);
        let (xt, yt, _) = hetero_data(&mut rng, 2000);
        let mut nn = StochasticNn::new(1, 1, cfg).unwrap();
        let mut prequential = Coverage::new(1);
        for i in 0..samples {
            if nn.is_predictable() {
                let (m, c) = nn.predict_one(&[x[(0, i)]], None).unwrap();
                prequential.add(&m, &c, &[y[(0, i)]]).unwrap();
            }
            nn.update(&[x[(0, i)]], &[y[(0, i)]]).unwrap();
        }
        let p = nn
            .predict(&GaussianBatch::deterministic(xt.clone()))
            .unwrap();
        let mut held_out = Coverage::new(1);
        held_out.add_batch(&p, &yt).unwrap();
        let truth = xt.map(|v| (3.0 * v).sin());
        let rmse = ((&p.mean - truth).norm_squared() / xt.ncols() as f64).sqrt();
        OnlineRun {
            prequential,
            held_out,
            rmse,
        }
    }

    type Preset = fn(u64) -> NnConfig;

    /// Mean over data seeds of (prequential ±1σ, ±2σ, held-out ±1σ, ±2σ, RMSE).
    fn mean_run(preset: Preset, mode: ErrorTargets, samples: usize, seeds: &[u64]) -> [f64; 5] {
        let mut sum = [0.0; 5];
        for &seed in seeds {
            let mut cfg = preset(seed);
            cfg.error_targets = mode;
            let r = online_hetero_run(cfg, samples, 100 + seed);
            let v = [
                r.prequential.pooled_1sd(),
                r.prequential.pooled_2sd(),
                r.held_out.pooled_1sd(),
                r.held_out.pooled_2sd(),
                r.rmse,
            ];
            for (s, v) in sum.iter_mut().zip(v) {
                *s += v / seeds.len() as f64;
            }
        }
        sum
    }

    /// With β = 0.1 the error net fits the 10/11-expectile of |F(x) − y|; for Gaussian
    /// noise that is 1.425σ, so even perfect out-of-sample targets cover ±1σ̂ 84.5% (±2σ̂
    /// 99.6%), and the large residuals of the first, poor models add to that: the
    /// prequential band reaches 0.95 (measured 0.81–0.95 here; on recorded pouring runs,
    /// whose errors are heavy-tailed, 59–85%). The paper's in-sample targets of a net
    /// that interpolates its few samples cover far less than 68%.
    #[test]
    fn out_of_sample_error_targets_are_calibrated_online() {
        // (preset, samples, data seeds, modes): the 3×200 net is measured on one seed
        let online_modes = [ErrorTargets::InSample, ErrorTargets::Prequential];
        let fast: (&str, Preset) = ("fast", NnConfig::fast);
        let online: (&str, Preset) = ("online", NnConfig::online);
        let cases = [
            (fast, 60, &[1u64, 2, 3][..], &ErrorTargets::ALL[..]),
            (online, 60, &[1][..], &online_modes[..]),
        ];
        for ((name, preset), samples, seeds, modes) in cases {
            println!(
                "preset {name}, {samples} samples online, data seeds {seeds:?}: ±1σ/±2σ coverage"
            );
            let mut paper_held_out = f64::NAN;
            for &mode in modes {
                let [p1, p2, h1, h2, rmse] = mean_run(preset, mode, samples, seeds);
                println!(
                    "  {:<12} prequential {p1:.3}/{p2:.3}  held-out {h1:.3}/{h2:.3}  RMSE {rmse:.4}",
                    mode.name()
                );
                let band = match mode {
                    ErrorTargets::InSample => {
                        paper_held_out = h1;
                        assert!(
                            h1 < 0.6 && p1 < 0.6,
                            "{name}: the paper's targets {p1} {h1}"
                        );
                        continue;
                    }
                    ErrorTargets::Prequential | ErrorTargets::CrossValidated => 0.6..=0.95,
                    ErrorTargets::Blend => 0.6..=0.85,
                };
                for (what, c) in [("prequential", p1), ("held-out", h1)] {
                    assert!(band.contains(&c), "{name} {mode}: {what} ±1σ coverage {c}");
                }
                assert!(
                    h1 > paper_held_out + 0.15,
                    "{name} {mode}: {h1} vs the paper's {paper_held_out}"
                );
            }
        }
    }

    #[test]
    fn fold_nets_survive_a_checkpoint_and_never_see_their_fold() {
        let mut cfg = NnConfig::fast(5);
        cfg.error_targets = ErrorTargets::CrossValidated;
        cfg.train_mean.max_updates = 60;
        cfg.train_err.max_updates = 60;
        let mut nn = StochasticNn::new(2, 1, cfg).unwrap();
        let mut rng = StdRng::seed_from_u64(10);
        let data: Vec<_> = (0..12).map(|_| sample(&mut rng)).collect();
        let mut checkpoint = None;
        for (i, (x, y)) in data.iter().enumerate() {
            nn.update(x, y).unwrap();
            if i == 5 {
                checkpoint = Some(nn.to_bytes().unwrap());
            }
        }
        let mut restored = StochasticNn::from_bytes(&checkpoint.unwrap()).unwrap();
        for (x, y) in &data[6..] {
            restored.update(x, y).unwrap();
        }
        assert_eq!(restored.to_bytes().unwrap(), nn.to_bytes().unwrap());
        // a fold net fits its training samples better than the samples of its fold
        let (held, seen) = nn.fold_net_errors();
        assert!(
            held > seen,
            "held-out error {held} vs training error {seen}"
        );
    }

    fn sample(rng: &mut StdRng) -> ([f64; 2], [f64; 1]) {
        let x = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        (x, [(2.0 * x[0]).sin() + x[1] * x[1]])
    }

    #[test]
    fn prequential_residuals_are_recorded_and_survive_a_checkpoint() {
        let mut cfg = NnConfig::fast(4);
        cfg.error_targets = ErrorTargets::Prequential;
        cfg.train_mean.max_updates = 100;
        cfg.train_err.max_updates = 100;
        let mut nn = StochasticNn::new(2, 1, cfg.clone()).unwrap();
        let mut rng = StdRng::seed_from_u64(9);
        let data: Vec<_> = (0..14).map(|_| sample(&mut rng)).collect();
        let mut checkpoint = None;
        for (i, (x, y)) in data.iter().enumerate() {
            let before = nn.is_predictable().then(|| {
                nn.predict_mean_deterministic(&DMatrix::from_column_slice(2, 1, x))
                    .unwrap()
            });
            nn.update(x, y).unwrap();
            let r = nn.prequential_residuals();
            match before {
                Some(f) => assert_eq!(r[(0, i)], (f[(0, 0)] - y[0]).abs(), "sample {i}"),
                None if i + 1 < cfg.min_samples => assert!(r[(0, i)].is_nan()),
                None => {
                    // the first training: leave-one-out residuals of the mean
                    for k in 0..=i {
                        let others: f64 = (0..=i).filter(|&j| j != k).map(|j| data[j].1[0]).sum();
                        let want = (data[k].1[0] - others / i as f64).abs();
                        assert!((r[(0, k)] - want).abs() < 1e-12, "sample {k}");
                    }
                }
            }
            if i == 6 {
                checkpoint = Some(nn.to_bytes().unwrap());
            }
        }
        assert!(nn.prequential_residuals().iter().all(|r| r.is_finite()));
        // checkpoint → restart → the same samples: the same model, byte for byte
        let mut restored = StochasticNn::from_bytes(&checkpoint.unwrap()).unwrap();
        for (x, y) in &data[7..] {
            restored.update(x, y).unwrap();
        }
        assert_eq!(restored.prequential_residuals(), nn.prequential_residuals());
        assert_eq!(restored.to_bytes().unwrap(), nn.to_bytes().unwrap());
        let slim = StochasticNn::from_bytes(&nn.to_bytes_without_data().unwrap()).unwrap();
        assert_eq!(slim.prequential_residuals().ncols(), 0);
        // deterministic from the seed, in every mode; the mode changes only the error net
        let run = |mode: ErrorTargets| {
            let mut m = StochasticNn::new(
                2,
                1,
                NnConfig {
                    error_targets: mode,
                    ..cfg.clone()
                },
            )
            .unwrap();
            for (x, y) in &data {
                m.update(x, y).unwrap();
            }
            m
        };
        let probe = GaussianBatch::deterministic(DMatrix::from_column_slice(2, 1, &[0.3, -0.2]));
        let paper = run(ErrorTargets::InSample);
        for mode in ErrorTargets::ALL {
            let (a, b) = (run(mode), run(mode));
            assert_eq!(a.to_bytes().unwrap(), b.to_bytes().unwrap(), "{mode}");
            for l in 0..paper.mean_net().num_layers() {
                assert_eq!(a.mean_net().weight(l), paper.mean_net().weight(l), "{mode}");
            }
            let (pa, pp) = (a.predict(&probe).unwrap(), paper.predict(&probe).unwrap());
            assert_eq!(pa.mean, pp.mean);
            assert_eq!(pa.cov == pp.cov, mode == ErrorTargets::InSample, "{mode}");
        }
    }

    #[test]
    #[ignore = "measurement: cargo test --release -p tasklevel-models -- --ignored --nocapture error_target_sweep"]
    fn error_target_sweep() {
        let presets: Vec<(&str, Preset)> = match std::env::var("SWEEP_PRESETS") {
            Ok(s) if s == "fast" => vec![("fast", NnConfig::fast)],
            Ok(s) if s == "online" => vec![("online", NnConfig::online)],
            _ => vec![("fast", NnConfig::fast), ("online", NnConfig::online)],
        };
        let samples: usize = std::env::var("SWEEP_SAMPLES")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(60);
        for (name, preset) in presets {
            for mode in ErrorTargets::ALL {
                for seed in [1u64, 2, 3] {
                    let [p1, p2, h1, h2, rmse] = mean_run(preset, mode, samples, &[seed]);
                    println!(
                        "{name:<7} {:<12} seed {seed}: prequential ±1σ {p1:.3} ±2σ {p2:.3} | held-out ±1σ {h1:.3} ±2σ {h2:.3} | RMSE {rmse:.4}",
                        mode.name()
                    );
                }
            }
        }
    }
}
