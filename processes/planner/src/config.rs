//! The planner's configuration file (TOML). Every key is optional; defaults below.

use serde::{Deserialize, Serialize};
use tasklevel_models::Precision;
use tasklevel_process::ProcessConfig;
use tasklevel_task::{ActionBounds, FeatureSet, Strategy};

/// The config keys with their defaults, for `planner --help`. A unit test checks that
/// every key of [`PlannerConfig`] is listed here with its default exactly as
/// `--print-config` writes it.
pub const KEYS_HELP: &str = "\
Config keys (TOML, all optional; `a.b = v` is key b of table [a]):
  seed = 1                 run seed; each plan's random starts and exploration come from the
                           request's own seed, derived from it by the simulator
  feature_set = \"compact\"  state features: \"compact\" (10,11,13,7,2), \"compact_collision\"
                           (10,11,14,7,2) or \"redundant\" (20,21,24,7,2)
  lock_step = true         answer a request only once the models are trained on every sample
                           it says were sent (reproducible, the paper's protocol)
  lock_step_timeout_ms = 120000  longest lock-step wait, ms; then answer with the models at
                           hand and flag the answer as timed out
  min_samples = 3          a stage is planned once its model holds this many samples; until
                           then its actions are random in bounds (exploratory)
  exploration = \"uniform\"  exploratory actions: \"uniform\" in the bounds (the paper) or
                           \"space_filling\" (the candidate farthest from past actions)
  explore_until_poured = 0.5  keep exploring after min_samples until a past episode poured at
                           least this fraction of its target (default: absent, the paper)
  max_exploration_episodes = 20  cap on the episodes explore_until_poured explores (0: off)
  random_starts = 8        gradient-ascent starts taken from the screen's best plans
                           (uniform random ones when screening <= random_starts)
  screening = 4096         plans of the screen's regular grid over the action box
  refine_levels = 5        levels of the beam refinement of the screen (0: none, at most 30)
  refine_width = 96        plans of the screen refined per level
  max_iterations = 100     DDP iteration cap (at least 1)
  threads = 2              threads each batch of plans is split over (1 to 64; the plans
                           do not depend on it)
  precision = \"f64\"        number format of the NN models' prediction products: \"f64\" or
                           \"f32\" (about twice as fast products; J moves by ~1e-6 relative)
  method = \"ddp\"           \"ddp\" (stochastic DDP, the paper) or a baseline: \"grid\", \"random\",
                           \"cem\", or \"nearest\" (no model: the best actions of the nearest
                           past contexts)
  search_budget = 10000    plans a baseline method evaluates per request (at least 1)
  past_starts = 4          best past episodes whose actions are added as starting points
  kappa = 0.0              weight of the summed reward standard deviations in J (> 0: optimistic)
  uncertainty = \"propagated\"  \"propagated\" (the paper), \"mean_only\" or \"own_error\"
  moment_gradients = false  true: DDP's gradient follows the predicted covariances too (the
                           whole J's, for the NN); false: means only with covariances held,
                           then finite differences (learns better here; the LWR always plans so)
  branch_calibration = false  with two strategies, compare the branches' J corrected by their
                           models' mean miss (return - prediction) over their last 20 planned
                           episodes (true; default false)
  keep_best_within_sd = 1.0  answer with the best past episode of a matching context unless
                           the plan's J beats its actions' by more than this many predicted
                           return standard deviations (default: absent, always the plan)
  keep_best_context_tolerance = 0.05  a past episode's context matches when every component
                           of its x0 is within this fraction of that component's spread over
                           the past episodes (components that never varied must be equal)
  action_noise.grasp = 0.0   standard deviation with which the grasp height ratio is carried out
  action_noise.pour_x = 0.0  same for the pouring point x, m
  action_noise.pour_z = 0.0  same for the pouring point z, m
  bounds.grasp = [0.0, 1.0]  bounds [lo, hi] of the grasp height ratio, within [0, 1]
  bounds.pour_x = [-0.15, 0.15]  bounds of the pouring point x, m (must match the simulator's)
  bounds.pour_z = [0.0, 0.16]  bounds of the pouring point z, m (must match the simulator's)
  bounds.shake_amplitude = [0.002, 0.012]  bounds of the shaking strategy's amplitude, m
  bounds.shake_frequency = [2.0, 8.0]  bounds of the shaking strategy's frequency, Hz
  strategies = [\"tip\"]     flow-control strategies the task may take (\"tip\", \"shake\"): every
                           branch a request allows is planned, the best one answered";

/// How exploratory actions are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Exploration {
    /// Uniform in the bounds (the paper).
    #[default]
    Uniform,
    /// The one of 256 uniform candidates farthest from every past episode's actions
    /// (in bound-normalised units): a space-filling design, so a few exploratory
    /// episodes cover the action space instead of clustering.
    SpaceFilling,
}

/// How the actions are optimised over the chain of models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum PlanMethod {
    /// Stochastic DDP from many starts (grid screen, beam refinement, past episodes).
    #[default]
    Ddp,
    /// The best point of a regular grid of about `search_budget` plans.
    Grid,
    /// The best of `search_budget` uniform random plans (and the past episodes').
    Random,
    /// The cross-entropy method, 64 plans per iteration, `search_budget` in all.
    Cem,
    /// No model: the actions of the past episode that did best among the few whose
    /// contexts (x0) are nearest the request's — what a practitioner tries first.
    Nearest,
}

impl PlanMethod {
    /// Every method, in the order of the comparison table.
    pub const ALL: [PlanMethod; 5] = [
        Self::Ddp,
        Self::Grid,
        Self::Random,
        Self::Cem,
        Self::Nearest,
    ];

    /// The name in planner.toml and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ddp => "ddp",
            Self::Grid => "grid",
            Self::Random => "random",
            Self::Cem => "cem",
            Self::Nearest => "nearest",
        }
    }
}

/// What the plan's objective does with the models' predicted uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Uncertainty {
    /// Push each stage's predicted Gaussian through the next model (its diagonal, the
    /// paper) and take the expected rewards under it.
    #[default]
    Propagated,
    /// Plan on the mean models only: each model sees the previous one's predicted mean
    /// and the rewards are taken at the predicted means.
    MeanOnly,
    /// Each model sees the previous one's predicted mean; the expected reward takes the
    /// error its own stage's model predicts there.
    OwnError,
}

/// How precisely the actions are carried out: standard deviations around the commanded
/// values, by action (0: exactly, the default). Plans are judged by what they give under
/// that spread (the evaluation pushes `N(a, sd²)` through the models), which keeps them
/// away from the edge of a band of good actions that the models draw too sharply or too
/// softly. Used by the propagated evaluation; `mean_only` and `own_error` ignore it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionNoise {
    /// Grasp height ratio.
    pub grasp: f64,
    /// Pouring point x, m.
    pub pour_x: f64,
    /// Pouring point z, m.
    pub pour_z: f64,
}

impl ActionNoise {
    /// Standard deviations of sub-process `sub`'s action, in action order.
    pub fn of(&self, sub: tasklevel_task::SubProcess) -> Vec<f64> {
        use tasklevel_task::SubProcess as S;
        match sub {
            S::Grasp => vec![self.grasp],
            S::MoveToPour => vec![self.pour_x, self.pour_z],
            // A shake's amplitude and frequency are carried out exactly.
            S::Shake => vec![0.0; 2],
            S::FlowControl | S::FlowToAmounts => vec![],
        }
    }

    fn validate(&self) -> anyhow::Result<()> {
        for (name, v) in [
            ("grasp", self.grasp),
            ("pour_x", self.pour_x),
            ("pour_z", self.pour_z),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                anyhow::bail!("planner config action_noise.{name} = {v} must be finite and >= 0");
            }
        }
        Ok(())
    }
}

/// Planner settings (the keys and defaults in one table: [`KEYS_HELP`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// Run seed (the launcher sets it). Default 1. Each plan's random starts and
    /// exploration come from the request's own seed, which the simulator derives from it.
    pub seed: u64,
    /// "compact" (10,11,13,7,2), "compact_collision" (10,11,14,7,2) or "redundant"
    /// (20,21,24,7,2). Default "compact".
    pub feature_set: FeatureSet,
    /// Wait for models trained on every sample the requester sent (reproducible, the
    /// paper's protocol). Default true. A request can also ask for it with its flag.
    pub lock_step: bool,
    /// Longest lock-step wait for models, milliseconds; then the planner answers with
    /// what it has and flags the answer as timed out. Default 120000.
    pub lock_step_timeout_ms: u64,
    /// A stage is plannable once its model holds at least this many samples (an earlier
    /// run's, when the learner reuses them, included); until then actions are random in
    /// bounds (exploratory). Default 3 (the paper).
    pub min_samples: u64,
    /// How exploratory actions are drawn: "uniform" (the paper) or "space_filling".
    /// Default "uniform".
    pub exploration: Exploration,
    /// Keep exploring after `min_samples` until some past episode poured at least this
    /// fraction of its own target (0.5: half of what it asked for); absent = do not (the
    /// paper). While every episode so far failed, the models have seen nothing of where
    /// the task succeeds, and planning on them only repeats the failures. (A fraction of
    /// the target, not a return: a return threshold is passed by pouring nothing when
    /// the target is small.)
    #[serde(skip_serializing_if = "Option::is_none")]
    pub explore_until_poured: Option<f64>,
    /// Upper bound on the episodes `explore_until_poured` keeps exploring (0 switches
    /// it off). Default 20.
    pub max_exploration_episodes: u64,
    /// Starts of the gradient ascent taken from the screen (its best distinct plans;
    /// uniform random ones when `screening` ≤ `random_starts`). Default 8
    /// (`DdpConfig::default()`).
    pub random_starts: usize,
    /// Plans of the screen's regular grid over the action box (`⌊screening^(1/P)⌋` per
    /// parameter). Default 4096.
    pub screening: usize,
    /// Levels of the beam refinement of the screen (the step halves at each; 0: none).
    /// Default 5.
    pub refine_levels: usize,
    /// Plans of the screen refined per level. Default 96.
    pub refine_width: usize,
    /// Iteration cap of DDP. Default 100.
    pub max_iterations: usize,
    /// Threads each batch of plans is split over (contiguous column blocks); the plans do
    /// not depend on it. In lock-step the other processes wait while the planner plans,
    /// so both cores of this machine are free then. Default 2.
    pub threads: usize,
    /// Number format of the NN models' prediction products (`Precision`): "f64", or
    /// "f32" (weights and batches rounded to f32, 8-lane FMA chains; the predicted
    /// moments move by ~1e-7 of their scale, the planned J by ~1e-6). Training stays
    /// in f64 in the learner; the LWR always predicts in f64. Default "f64".
    pub precision: Precision,
    /// "ddp" (the paper's stochastic DDP), or a baseline: "grid", "random", "cem"
    /// (each judging plans by the same J). Default "ddp".
    pub method: PlanMethod,
    /// Plans a baseline method evaluates per request (about what DDP evaluates with the
    /// defaults). Default 10000.
    pub search_budget: usize,
    /// Best past episodes whose actions are added as starting points. Default 4.
    pub past_starts: usize,
    /// κ: weight of the summed reward standard deviations (> 0 optimistic). Default 0.
    pub kappa: f64,
    /// "propagated" (the paper), "mean_only" or "own_error". Default "propagated".
    pub uncertainty: Uncertainty,
    /// True: DDP's backward pass follows the predicted covariances as well as the means,
    /// so its gradient is the whole J's (for models with moment gradients: the NN).
    /// False: the means only, with the covariances held, finished by finite differences
    /// of J on the best starts (the design's original; models without moment gradients,
    /// the LWR, always plan so). Default false: over 10 seeds the NN learned twice as
    /// close to the target with it (README, "The planner's gradient"); the exact
    /// gradient optimises the models' predicted variance more sharply than it deserves.
    pub moment_gradients: bool,
    /// Answer with the best past episode's actions (the highest observed return) among
    /// the past episodes of a matching context (`keep_best_context_tolerance`) unless
    /// the optimised plan's objective J beats the models' J for them, from the current
    /// state, by more than this many of the plan's predicted return standard deviations:
    /// a gain the models are not sure of does not justify leaving what worked in the same
    /// situation. Such an answer is flagged as replayed (episodes.csv `replayed`). Absent
    /// or 0: always the optimised plan (the paper, and the default).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub keep_best_within_sd: Option<f64>,
    /// With more than one strategy, compare the branches' J corrected by how far their
    /// models' predicted returns missed the returns of their last 20 planned episodes
    /// (mean of return − prediction, once every branch has 5 of them). Default false.
    pub branch_calibration: bool,
    /// With `keep_best_within_sd`: a past episode's context matches the request's when
    /// every component of their x0 differs by at most this fraction of the component's
    /// spread (max − min) over the past episodes; a component that never varied must be
    /// equal. Default 0.05.
    pub keep_best_context_tolerance: f64,
    /// Table `[action_noise]`: `grasp`, `pour_x`, `pour_z`, the standard deviations with
    /// which actions are carried out (see [`ActionNoise`]). Default all 0.
    pub action_noise: ActionNoise,
    /// Box bounds of the planned actions, table `[bounds]`: `grasp` (ratio, within
    /// [0, 1]), `pour_x` and `pour_z` (m), each `[lo, hi]` with lo < hi. Default
    /// grasp [0, 1], pour_x [-0.15, 0.15], pour_z [0, 0.16] (`ActionBounds::default`).
    /// Exploratory and optimised actions both stay inside; they must match the
    /// simulator's.
    pub bounds: ActionBounds,
    /// The flow-control strategies the task may take (`"tip"`, `"shake"`): the planner
    /// plans every branch a request allows and answers with the best. Default ["tip"].
    pub strategies: Vec<Strategy>,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        let ddp = tasklevel_ddp::DdpConfig::default();
        Self {
            seed: 1,
            feature_set: FeatureSet::Compact,
            lock_step: true,
            lock_step_timeout_ms: 120_000,
            min_samples: 3,
            exploration: Exploration::Uniform,
            explore_until_poured: None,
            max_exploration_episodes: 20,
            random_starts: ddp.random_starts,
            screening: ddp.screening,
            refine_levels: ddp.refine.levels,
            refine_width: ddp.refine.width,
            max_iterations: ddp.max_iterations,
            threads: 2,
            precision: Precision::F64,
            method: PlanMethod::Ddp,
            search_budget: 10_000,
            past_starts: 4,
            kappa: 0.0,
            uncertainty: Uncertainty::Propagated,
            moment_gradients: false,
            action_noise: ActionNoise::default(),
            keep_best_within_sd: None,
            branch_calibration: false,
            keep_best_context_tolerance: 0.05,
            bounds: ActionBounds::default(),
            strategies: vec![Strategy::Tip],
        }
    }
}

impl ProcessConfig for PlannerConfig {
    type Invalid = anyhow::Error;

    /// Checks values: a known feature set, finite numbers, at least one iteration and
    /// one search plan, at most 30 refinement levels, valid bounds and action noise. The
    /// error names the key.
    fn validate(&self) -> anyhow::Result<()> {
        if self.strategies.is_empty() {
            anyhow::bail!("planner config strategies = [] (at least one of \"tip\", \"shake\")");
        }
        if self.search_budget == 0 {
            anyhow::bail!("planner config search_budget must be at least 1");
        }
        if self
            .explore_until_poured
            .is_some_and(|f| !(f.is_finite() && f > 0.0))
        {
            anyhow::bail!("planner config explore_until_poured must be a fraction > 0");
        }
        if self
            .keep_best_within_sd
            .is_some_and(|m| !(m.is_finite() && m >= 0.0))
        {
            anyhow::bail!("planner config keep_best_within_sd must be finite and >= 0");
        }
        if !(self.keep_best_context_tolerance.is_finite()
            && self.keep_best_context_tolerance >= 0.0)
        {
            anyhow::bail!("planner config keep_best_context_tolerance must be finite and >= 0");
        }
        if !self.kappa.is_finite() {
            anyhow::bail!("planner config kappa must be finite");
        }
        if self.max_iterations == 0 {
            anyhow::bail!("planner config max_iterations must be at least 1");
        }
        if !(1..=64).contains(&self.threads) {
            anyhow::bail!(
                "planner config threads = {} must be in 1..=64",
                self.threads
            );
        }
        if self.refine_levels > 30 {
            anyhow::bail!("planner config refine_levels must be at most 30");
        }
        self.bounds
            .validate()
            .map_err(|e| anyhow::anyhow!("planner config {e}"))?;
        self.action_noise.validate()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_method_names_are_the_config_and_command_line_names() {
        use clap::ValueEnum;
        assert_eq!(PlanMethod::value_variants(), PlanMethod::ALL);
        for m in PlanMethod::ALL {
            let toml_name = toml::Value::try_from(m).expect("serialises");
            assert_eq!(toml_name.as_str(), Some(m.name()));
            assert_eq!(PlanMethod::from_str(m.name(), false), Ok(m));
        }
    }

    /// `(key, value)` of every entry, tables flattened to dotted keys.
    fn flatten(prefix: &str, table: &toml::Table, out: &mut Vec<(String, String)>) {
        for (k, v) in table {
            let key = format!("{prefix}{k}");
            match v {
                toml::Value::Table(t) => flatten(&format!("{key}."), t, out),
                v => out.push((key, v.to_string())),
            }
        }
    }

    #[test]
    fn every_config_key_is_in_the_help_with_its_default() -> anyhow::Result<()> {
        let mut keys = Vec::new();
        flatten(
            "",
            &toml::from_str(&PlannerConfig::default().to_toml())?,
            &mut keys,
        );
        assert!(keys.len() >= 20, "{keys:?}");
        for (key, value) in &keys {
            let line = format!("  {key} = {value} ");
            assert!(KEYS_HELP.contains(&line), "KEYS_HELP lacks {line:?}");
        }
        // The keys that are absent by default are listed with an example value.
        let c = PlannerConfig {
            explore_until_poured: Some(0.5),
            keep_best_within_sd: Some(1.0),
            ..PlannerConfig::default()
        };
        let mut all = Vec::new();
        flatten("", &toml::from_str(&c.to_toml())?, &mut all);
        assert_eq!(all.len(), keys.len() + 2);
        for (key, _) in &all {
            assert!(
                KEYS_HELP.contains(&format!("  {key} = ")),
                "KEYS_HELP lacks {key}"
            );
        }
        Ok(())
    }

    #[test]
    fn the_toml_written_reads_back_to_the_same_config() -> anyhow::Result<()> {
        for c in [
            PlannerConfig::default(),
            PlannerConfig {
                explore_until_poured: Some(0.5),
                keep_best_within_sd: Some(0.5),
                method: PlanMethod::Cem,
                action_noise: ActionNoise {
                    grasp: 0.01,
                    ..ActionNoise::default()
                },
                ..PlannerConfig::default()
            },
        ] {
            let back: PlannerConfig = toml::from_str(&c.to_toml())?;
            back.validate()?;
            assert_eq!(back, c);
        }
        Ok(())
    }

    #[test]
    fn search_defaults_follow_the_ddp_planner() -> anyhow::Result<()> {
        let (c, d) = (
            PlannerConfig::default(),
            tasklevel_ddp::DdpConfig::default(),
        );
        assert_eq!(
            (c.random_starts, c.screening),
            (d.random_starts, d.screening)
        );
        assert_eq!(
            (c.refine_levels, c.refine_width),
            (d.refine.levels, d.refine.width)
        );
        assert_eq!(c.max_iterations, d.max_iterations);
        let c: PlannerConfig = toml::from_str("refine_levels = 0\nrefine_width = 10\n")?;
        c.validate()?;
        assert_eq!((c.refine_levels, c.refine_width), (0, 10));
        let c: PlannerConfig = toml::from_str("refine_levels = 31\n")?;
        let e = c.validate().expect_err("too many levels");
        assert!(e.to_string().contains("refine_levels"), "{e}");
        Ok(())
    }

    #[test]
    fn uncertainty_is_propagated_unless_mean_only_is_asked_for() -> anyhow::Result<()> {
        assert_eq!(
            PlannerConfig::default().uncertainty,
            Uncertainty::Propagated
        );
        let c: PlannerConfig = toml::from_str("uncertainty = \"mean_only\"\n")?;
        assert_eq!(c.uncertainty, Uncertainty::MeanOnly);
        let e = toml::from_str::<PlannerConfig>("uncertainty = \"none\"\n")
            .expect_err("unknown variant");
        assert!(e.to_string().contains("mean_only"), "{e}");
        Ok(())
    }

    #[test]
    fn bounds_are_read_from_a_table_and_checked() -> anyhow::Result<()> {
        let c: PlannerConfig =
            toml::from_str("[bounds]\ngrasp = [0.2, 0.6]\npour_x = [0.0, 0.05]\n")?;
        c.validate()?;
        assert_eq!(c.bounds.grasp, [0.2, 0.6]);
        assert_eq!(c.bounds.pour_x, [0.0, 0.05]);
        assert_eq!(c.bounds.pour_z, ActionBounds::default().pour_z);
        assert_eq!(
            toml::from_str::<PlannerConfig>("")?,
            PlannerConfig::default()
        );
        for (text, named) in [
            ("[bounds]\ngrasp = [0.6, 0.2]", "bounds.grasp"),
            ("[bounds]\npour_x = [0.1, 0.1]", "bounds.pour_x"),
            ("[bounds]\npour_z = [0.0, inf]", "bounds.pour_z"),
            ("[bounds]\npour_z = [nan, 0.1]", "bounds.pour_z"),
            ("[bounds]\ngrasp = [-0.1, 0.5]", "within [0, 1]"),
            ("[bounds]\ngrasp = [0.5, 1.5]", "within [0, 1]"),
        ] {
            let c: PlannerConfig = toml::from_str(text)?;
            let e = c.validate().expect_err(text);
            assert!(e.to_string().contains(named), "{text}: {e}");
        }
        let e = toml::from_str::<PlannerConfig>("[bounds]\npour_y = [0.0, 0.1]").expect_err("key");
        assert!(e.to_string().contains("pour_y"), "{e}");
        Ok(())
    }

    #[test]
    fn action_noise_is_read_by_action_and_checked() -> anyhow::Result<()> {
        let c: PlannerConfig = toml::from_str("[action_noise]\npour_x = 0.01\npour_z = 0.005\n")?;
        c.validate()?;
        use tasklevel_task::SubProcess as S;
        assert_eq!(c.action_noise.of(S::MoveToPour), vec![0.01, 0.005]);
        assert_eq!(c.action_noise.of(S::Grasp), vec![0.0]);
        assert!(c.action_noise.of(S::FlowControl).is_empty());
        for text in [
            "[action_noise]\ngrasp = -0.1",
            "[action_noise]\npour_x = nan",
        ] {
            let c: PlannerConfig = toml::from_str(text)?;
            let e = c.validate().expect_err(text);
            assert!(e.to_string().contains("action_noise."), "{text}: {e}");
        }
        assert!(toml::from_str::<PlannerConfig>("[action_noise]\npour_y = 0.1").is_err());
        Ok(())
    }
}
