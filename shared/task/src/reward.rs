//! The end reward `R = −w_t (a_trg − a_pour)² − w_s s²` with `s` the scaled spill, as a
//! function of `x4 = (a_pour / a_trg, s)`; its weights, and how a run changes the target
//! or the weights from an episode on (the models stay: the reward changes, the
//! sub-processes do not).

use crate::error::TaskError;
use crate::{DEFAULT_TARGET, SPILL_SCALE};
use serde::{Deserialize, Serialize};

/// The smallest target: the amounts are states as fractions of the target.
pub const MIN_TARGET: f64 = 0.05;

/// Weights of the end reward. The defaults make missing the target by 0.1 cost as much
/// as spilling 10 % of the material (1 each).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardWeights {
    /// Weight of the squared target error (default 100).
    pub target_weight: f64,
    /// Weight of the squared spill feature `s = 10 · spilled` (default 1).
    pub spill_weight: f64,
}

impl Default for RewardWeights {
    fn default() -> Self {
        Self {
            target_weight: 100.0,
            spill_weight: 1.0,
        }
    }
}

impl RewardWeights {
    /// Both weights finite and ≥ 0, not both 0; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        for (name, w) in [
            ("target_weight", self.target_weight),
            ("spill_weight", self.spill_weight),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(format!("reward.{name} = {w} (must be finite and >= 0)"));
            }
        }
        if self.target_weight == 0.0 && self.spill_weight == 0.0 {
            return Err("reward: target_weight and spill_weight are both 0".into());
        }
        Ok(())
    }
}

/// The end reward of one episode: the amount asked for and how misses weigh.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Reward {
    /// Target amount a_trg, fraction of the material.
    pub target: f64,
    /// The weights.
    pub weights: RewardWeights,
}

impl Default for Reward {
    fn default() -> Self {
        Self::new(DEFAULT_TARGET)
    }
}

impl Reward {
    /// The reward for `target` with the default weights.
    pub fn new(target: f64) -> Self {
        Self {
            target,
            weights: RewardWeights::default(),
        }
    }

    /// Its parameters as messages carry them: `[target, target_weight, spill_weight]`.
    pub fn params(&self) -> [f64; 3] {
        [
            self.target,
            self.weights.target_weight,
            self.weights.spill_weight,
        ]
    }

    /// From message parameters: `[target]` (default weights) or `[target, target_weight,
    /// spill_weight]`; none gives the default reward.
    pub fn from_params(p: &[f64]) -> Result<Self, TaskError> {
        let r = match *p {
            [] => Self::default(),
            [target] => Self::new(target),
            [target, target_weight, spill_weight] => Self {
                target,
                weights: RewardWeights {
                    target_weight,
                    spill_weight,
                },
            },
            _ => {
                return Err(TaskError::Dim {
                    what: "reward parameters",
                    expected: 3,
                    got: p.len(),
                });
            }
        };
        if !r.params().iter().all(|v| v.is_finite()) {
            return Err(TaskError::NonFinite("reward parameters"));
        }
        if !(r.target >= MIN_TARGET && r.target <= 1.0) {
            return Err(TaskError::BadTarget(r.target));
        }
        Ok(r)
    }

    /// The weights of the quadratic `R(x4) = −c₀ (1 − x4[0])² − c₁ x4[1]²` in `x4 =
    /// (poured / target, spill)`: `c₀ = w_t · target²`, `c₁ = w_s`.
    pub fn x4_weights(&self) -> [f64; 2] {
        let w = &self.weights;
        [w.target_weight * self.target * self.target, w.spill_weight]
    }

    /// `R(x4) = −w_t (target − target · x4[0])² − w_s x4[1]²` with `x4 = (poured /
    /// target, spill)`.
    pub fn value(&self, x4: &[f64]) -> Result<f64, TaskError> {
        let [share, spill] = x4_parts(x4)?;
        let [c0, c1] = self.x4_weights();
        let r = -c0 * (1.0 - share).powi(2) - c1 * spill * spill;
        if r.is_finite() {
            Ok(r)
        } else {
            Err(TaskError::NonFinite("reward"))
        }
    }

    /// The reward of measured amounts (fractions of the material).
    pub fn of_amounts(&self, poured: f64, spilled: f64) -> Result<f64, TaskError> {
        self.value(&[poured / self.target, SPILL_SCALE * spilled])
    }

    /// Gradient of [`value`](Self::value) with respect to `x4`.
    pub fn gradient(&self, x4: &[f64]) -> Result<[f64; 2], TaskError> {
        let [share, spill] = x4_parts(x4)?;
        let [c0, c1] = self.x4_weights();
        Ok([2.0 * c0 * (1.0 - share), -2.0 * c1 * spill])
    }

    /// Hessian with respect to `x4` (constant: the reward is quadratic).
    pub fn hessian(&self) -> [[f64; 2]; 2] {
        let [c0, c1] = self.x4_weights();
        [[-2.0 * c0, 0.0], [0.0, -2.0 * c1]]
    }

    /// Closed-form expected reward for `x4 ~ N(mean, diag(var))` (exact: R is quadratic).
    pub fn expected(&self, mean: &[f64], var: &[f64]) -> Result<f64, TaskError> {
        let r = self.value(mean)?;
        let [v0, v1] = x4_parts(var)?;
        let [c0, c1] = self.x4_weights();
        Ok(r - c0 * v0 - c1 * v1)
    }
}

fn x4_parts(x4: &[f64]) -> Result<[f64; 2], TaskError> {
    match x4 {
        [a, b] if a.is_finite() && b.is_finite() => Ok([*a, *b]),
        [_, _] => Err(TaskError::NonFinite("x4")),
        _ => Err(TaskError::Dim {
            what: "x4",
            expected: 2,
            got: x4.len(),
        }),
    }
}

/// From episode `from_episode` on, the reward's target amount is `target`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetChange {
    /// First episode with the new target.
    pub from_episode: u64,
    /// Target amount (fraction of the material).
    pub target: f64,
}

/// From episode `from_episode` on, the reward weighs misses with the weights given
/// (a weight left out stays as it was).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightChange {
    /// First episode with the new weights.
    pub from_episode: u64,
    /// New weight of the squared target error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_weight: Option<f64>,
    /// New weight of the squared spill feature.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spill_weight: Option<f64>,
}

/// Something that takes effect from an episode on.
trait FromEpisode {
    fn first_episode(&self) -> u64;
}

impl FromEpisode for TargetChange {
    fn first_episode(&self) -> u64 {
        self.from_episode
    }
}

impl FromEpisode for WeightChange {
    fn first_episode(&self) -> u64 {
        self.from_episode
    }
}

/// The changes in effect at `episode`, in order.
fn in_effect<C: FromEpisode>(changes: &[C], episode: u64) -> impl Iterator<Item = &C> {
    changes.iter().filter(move |c| c.first_episode() <= episode)
}

/// Checks that the episodes of `changes` strictly increase; the error names `key`.
fn check_order<C: FromEpisode>(key: &str, changes: &[C]) -> Result<(), String> {
    for (i, pair) in changes.windows(2).enumerate() {
        let (a, b) = (pair[0].first_episode(), pair[1].first_episode());
        if b <= a {
            return Err(format!(
                "{key}[{}]: from_episode {b} does not come after {a}",
                i + 1
            ));
        }
    }
    Ok(())
}

/// The target of episode `episode`: that of the last change at or before it, else
/// `initial`.
pub fn target_at(initial: f64, changes: &[TargetChange], episode: u64) -> f64 {
    in_effect(changes, episode)
        .last()
        .map_or(initial, |c| c.target)
}

/// The weights of episode `episode`: `initial` with every change up to it applied.
pub fn weights_at(initial: RewardWeights, changes: &[WeightChange], episode: u64) -> RewardWeights {
    in_effect(changes, episode).fold(initial, |w, c| RewardWeights {
        target_weight: c.target_weight.unwrap_or(w.target_weight),
        spill_weight: c.spill_weight.unwrap_or(w.spill_weight),
    })
}

/// Checks target changes: each target a fraction in [0, 1], episodes strictly
/// increasing. The error names the first bad change.
pub fn validate_target_changes(changes: &[TargetChange]) -> Result<(), String> {
    for (i, c) in changes.iter().enumerate() {
        if !(c.target.is_finite() && (MIN_TARGET..=1.0).contains(&c.target)) {
            return Err(format!(
                "target_changes[{i}]: target {} is not a fraction in [{MIN_TARGET}, 1]",
                c.target
            ));
        }
    }
    check_order("target_changes", changes)
}

/// Checks weight changes against `initial`: every weight finite and ≥ 0 once applied,
/// episodes strictly increasing. The error names the first bad change.
pub fn validate_weight_changes(
    initial: RewardWeights,
    changes: &[WeightChange],
) -> Result<(), String> {
    initial.validate()?;
    let mut w = initial;
    for (i, c) in changes.iter().enumerate() {
        if c.target_weight.is_none() && c.spill_weight.is_none() {
            return Err(format!("reward_changes[{i}]: changes no weight"));
        }
        w = weights_at(w, std::slice::from_ref(c), c.from_episode);
        w.validate()
            .map_err(|e| format!("reward_changes[{i}]: {e}"))?;
    }
    check_order("reward_changes", changes)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_target_and_the_weights_of_an_episode_are_the_last_changes_before_it() {
        let changes = [
            TargetChange {
                from_episode: 40,
                target: 0.3,
            },
            TargetChange {
                from_episode: 50,
                target: 0.7,
            },
        ];
        assert_eq!(target_at(0.5, &changes, 0), 0.5);
        assert_eq!(target_at(0.5, &changes, 39), 0.5);
        assert_eq!(target_at(0.5, &changes, 40), 0.3);
        assert_eq!(target_at(0.5, &changes, 49), 0.3);
        assert_eq!(target_at(0.5, &changes, 50), 0.7);
        assert_eq!(target_at(0.5, &[], 9), 0.5);
        assert!(validate_target_changes(&changes).is_ok());
        let back = [changes[1], changes[0]];
        assert!(validate_target_changes(&back).unwrap_err().contains("[1]"));
        let bad = [TargetChange {
            from_episode: 1,
            target: 1.5,
        }];
        assert!(validate_target_changes(&bad).unwrap_err().contains("1.5"));

        let base = RewardWeights::default();
        let w = [
            WeightChange {
                from_episode: 60,
                target_weight: None,
                spill_weight: Some(4.0),
            },
            WeightChange {
                from_episode: 70,
                target_weight: Some(50.0),
                spill_weight: None,
            },
        ];
        assert_eq!(weights_at(base, &w, 59), base);
        assert_eq!(weights_at(base, &w, 60).spill_weight, 4.0);
        assert_eq!(weights_at(base, &w, 60).target_weight, 100.0);
        let later = weights_at(base, &w, 75);
        assert_eq!((later.target_weight, later.spill_weight), (50.0, 4.0));
        assert!(validate_weight_changes(base, &w).is_ok());
        let neg = [WeightChange {
            from_episode: 3,
            target_weight: None,
            spill_weight: Some(-1.0),
        }];
        let e = validate_weight_changes(base, &neg).unwrap_err();
        assert!(
            e.contains("reward_changes[0]") && e.contains("spill_weight"),
            "{e}"
        );
        let empty = [WeightChange {
            from_episode: 3,
            target_weight: None,
            spill_weight: None,
        }];
        assert!(validate_weight_changes(base, &empty).is_err());
        assert!(validate_weight_changes(base, &[w[1], w[0]]).is_err());
    }

    #[test]
    fn reward_properties() {
        let r = Reward::new(0.5);
        // Maximum 0 at the target with no spill (x4[0] = poured / target = 1).
        assert_eq!(r.value(&[1.0, 0.0]).unwrap(), 0.0);
        assert_eq!(r.of_amounts(0.5, 0.0).unwrap(), 0.0);
        assert!(r.value(&[0.8, 0.0]).unwrap() < 0.0);
        // Missing by 0.1 costs as much as spilling 10 %.
        let miss = r.of_amounts(0.4, 0.0).unwrap();
        let spill = r.of_amounts(0.5, 0.1).unwrap();
        assert!((miss - spill).abs() < 1e-12);
        assert!((miss + 1.0).abs() < 1e-12);
        // Symmetric in the target error, monotone in spill.
        let a = r.of_amounts(0.3, 0.05).unwrap();
        let b = r.of_amounts(0.7, 0.05).unwrap();
        assert!((a - b).abs() < 1e-12);
        assert!(r.value(&[1.0, 1.0]).unwrap() < r.value(&[1.0, 0.5]).unwrap());
        // Changing the target changes the optimum in amounts, and not in x4.
        assert_eq!(Reward::new(0.3).of_amounts(0.3, 0.0).unwrap(), 0.0);
        assert!(Reward::new(0.3).of_amounts(0.5, 0.0).unwrap() < -3.99);
        assert_eq!(Reward::new(0.3).value(&[1.0, 0.0]).unwrap(), 0.0);
        // A heavier spill weight costs more for the same spill.
        let heavy = Reward {
            weights: RewardWeights {
                spill_weight: 4.0,
                ..RewardWeights::default()
            },
            ..r
        };
        assert!((heavy.of_amounts(0.5, 0.1).unwrap() + 4.0).abs() < 1e-12);
        // Gradient and Hessian by finite differences.
        for rw in [r, heavy] {
            let x = [0.37, 0.8];
            let g = rw.gradient(&x).unwrap();
            let h = 1e-6;
            for i in 0..2 {
                let (mut xp, mut xm) = (x, x);
                xp[i] += h;
                xm[i] -= h;
                let fd = (rw.value(&xp).unwrap() - rw.value(&xm).unwrap()) / (2.0 * h);
                assert!((fd - g[i]).abs() < 1e-5, "{i}: {fd} vs {}", g[i]);
                let (gp, gm) = (rw.gradient(&xp).unwrap(), rw.gradient(&xm).unwrap());
                for j in 0..2 {
                    let fd2 = (gp[j] - gm[j]) / (2.0 * h);
                    assert!((fd2 - rw.hessian()[j][i]).abs() < 1e-5);
                }
            }
        }
        assert!(r.value(&[0.1]).is_err());
        assert!(r.value(&[f64::NAN, 0.0]).is_err());
        // Message parameters round trip; one value is a target with default weights.
        assert_eq!(Reward::from_params(&heavy.params()).unwrap(), heavy);
        assert_eq!(Reward::from_params(&[0.5]).unwrap(), r);
        assert_eq!(Reward::from_params(&[]).unwrap(), Reward::default());
        assert!(Reward::from_params(&[0.5, 1.0]).is_err());
        assert!(Reward::from_params(&[f64::NAN]).is_err());
        assert!(
            Reward::from_params(&[0.0]).is_err(),
            "a target of 0 pours nothing"
        );
    }

    #[test]
    fn expected_reward_matches_monte_carlo() {
        // Deterministic quasi-random check of E[R] for a Gaussian x4 (Box-Muller over a
        // fixed grid of uniforms), with the default and with other weights.
        let (m, v): ([f64; 2], [f64; 2]) = ([0.84, 0.3], [0.016, 0.09]);
        for r in [
            Reward::new(0.5),
            Reward {
                target: 0.3,
                weights: RewardWeights {
                    target_weight: 30.0,
                    spill_weight: 5.0,
                },
            },
        ] {
            let n = 200;
            let mut sum = 0.0;
            for i in 0..n {
                for j in 0..n {
                    let u1 = (i as f64 + 0.5) / n as f64;
                    let u2 = (j as f64 + 0.5) / n as f64;
                    let rad = (-2.0 * u1.ln()).sqrt();
                    let z0 = rad * (std::f64::consts::TAU * u2).cos();
                    let z1 = rad * (std::f64::consts::TAU * u2).sin();
                    let x = [m[0] + v[0].sqrt() * z0, m[1] + v[1].sqrt() * z1];
                    sum += r.value(&x).unwrap();
                }
            }
            let mc = sum / (n * n) as f64;
            let cf = r.expected(&m, &v).unwrap();
            assert!((mc - cf).abs() < 0.01 * cf.abs().max(1.0), "{mc} vs {cf}");
        }
    }
}
