//! The learner's configuration: a TOML file (serde, `deny_unknown_fields`) in which
//! every key has a documented default; the launcher fills `seed`, `feature_set` and
//! `model` from its `[run]` table, and CLI flags override single keys.
//!
//! `learner --print-config` writes the defaults as TOML.

use serde::{Deserialize, Serialize};
use tasklevel_models::{
    ErrorCalibration, ErrorTargets, ErrorTerm, LwrConfig, NnConfig, PropagationMode,
};
use tasklevel_process::ProcessConfig;
use tasklevel_task::FeatureSet;

/// Every key with its default, as shown by `--help` (kept next to the struct so the two
/// are read together).
pub const KEYS_HELP: &str = "\
Config keys (TOML, all optional):
  seed = 1                 run seed; the model of stage n is seeded with seed*1000 + n
  feature_set = \"compact\"  state features: \"compact\" (10,11,13,7,2), \"compact_collision\"
                           (10,11,14,7,2) or \"redundant\" (20,21,24,7,2)
  model = \"nn\"             \"nn\" (stochastic neural network) or \"lwr\" (locally weighted regression)
  strategies = [\"tip\"]     the task's flow-control strategies (\"tip\", \"shake\"): with shaking
                           a fifth model (stage 4) learns it; both feed the one stage-3 model
  nn_preset = \"fast\"       NN settings: \"paper\" (3x200, AdaDelta), \"adam\" (3x200, Adam),
                           \"fast\" (2x32, Adam), \"online\" (3x200, Adam, <=400 updates per net)
  error_targets = \"in_sample\"  NN error net targets: \"in_sample\" (|F(x)-y| of the mean net
                           just trained on x, the paper), \"prequential\" (|F(x)-y| of the mean
                           net before x joined: out-of-sample), \"blend\" (the mean of the two),
                           \"cross_validated\" (|F_j(x)-y| of one of 4 fold nets never trained on x)
  propagation = \"diagonal\"  how a Gaussian input goes through the NN: \"diagonal\" (the paper),
                           \"linearized\" (J S J^T), \"low_rank\", \"full_covariance\"
  error_term = \"at_mean\"   the error net's variance: \"at_mean\" (dF(mu)^2, the paper) or
                           \"expected\" (its mean over the input distribution)
  hidden = [32, 32]        override the preset's hidden layer sizes (default: the preset's)
  max_updates = 600        override the preset's mini-batch updates per retrain (default: the preset's)
  weight_decay = 0.001     NN only: L2 penalty on the nets' weights (standardised units; default 0,
                           the paper): with few samples, inputs the outcome hardly depends on
                           keep small weights instead of explaining the samples
  error_neg_weight = 0.1   weight of over-predicted errors in the error net's loss, where an
                           under-predicted error costs 1 (the paper's 0.1; 1 is a symmetric loss)
  linear_ridge = 1.0       NN only: a linear part under the mean net, refit by ridge regression
                           with this penalty (standardised units) at every retrain; the nets
                           learn what it leaves (default: none, the paper)
  disagreement = 1.0       NN with cross_validated error targets only: add w times the fold
                           nets' spread at the input ((K-1)/K sum_j (F_j - mean)^2, the
                           jackknife variance of the fit) to the predicted variance, so it
                           grows where no sample was (default 0, the paper)
  error_calibration = \"none\"  NN only: the error net's output as the standard deviation
                           (\"none\", the paper) or divided by what its loss learns of Gaussian
                           residuals (\"gaussian\": sqrt(pi/2) larger with the symmetric loss)
  min_samples = 3          a model is trained (and predictable) from this many samples on (NN and LWR)
  checkpoint_every = 1     checkpoint a stage's model after every k-th retrain (0 = only on clean exit)
  snapshot_every = 0       every k episodes keep the models in models/after-episode-<N>/ (0 = never)
  train_every_sample = true  retrain after every new sample (the paper's protocol, bit-reproducible);
                           false: samples of a stage that wait together are added and trained once
  source = 0               source id in the learner's acks and model updates
  prior = { log = \"runs/x/transitions.log\", stages = [2, 3] }
                           model reuse: the listed stages learn first from that earlier run's
                           transitions (a log file or a run directory), then from this run's;
                           the other stages start empty (default: none)
  prior = { ..., shake_from_tip = true }
                           shaking's flow-control model (stage 4) also learns first from that
                           run's tipping flow-control transitions (stage 2), its actions set to
                           the middle of their bounds: where the flow lands follows the lip's
                           place the same way; its own samples teach how shaking differs
                           (default false)";

/// Default of `error_targets`: the paper's until a study over seeds picks another. On
/// recorded runs the out-of-sample modes are far better calibrated, but with
/// prequential targets the κ = 0 planner stopped pouring in 2 of 3 seeds
/// (shared/models/README.md, "Error targets").
pub const DEFAULT_ERROR_TARGETS: ErrorTargets = ErrorTargets::InSample;

/// Which model learns each stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ModelChoice {
    /// The stochastic neural network (ARCHITECTURE.md, “Stochastic network”).
    #[default]
    Nn,
    /// Locally weighted regression (ARCHITECTURE.md, “Locally weighted regression”).
    Lwr,
}

impl ModelChoice {
    /// Name as used in configs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Nn => "nn",
            Self::Lwr => "lwr",
        }
    }
}

/// Base settings of the stochastic NN.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum NnPreset {
    /// The paper: 3×200 ReLU, AdaDelta, ≤ 5000 updates, dropout 0.01, no standardisation.
    Paper,
    /// 3×200 with Adam and standardisation.
    Adam,
    /// 2×32 with Adam, ≤ 600 updates, standardised (quick online runs and tests).
    #[default]
    Fast,
    /// 3×200 with Adam and standardisation, ≤ 400 updates per net and retrain (the
    /// paper's architecture at a cost an online run can pay).
    Online,
}

impl NnPreset {
    /// Name as used in configs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Adam => "adam",
            Self::Fast => "fast",
            Self::Online => "online",
        }
    }
}

/// A value of the configuration is out of its valid range (the message names the key).
#[derive(Debug, thiserror::Error)]
#[error("invalid learner config: {0}")]
pub struct InvalidConfig(pub String);

/// The learner's configuration (see [`KEYS_HELP`] for the keys and defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Run seed (default 1). The model of stage n is seeded with `seed·1000 + n`.
    pub seed: u64,
    /// State features, `"compact"` or `"redundant"` (default `"compact"`).
    pub feature_set: FeatureSet,
    /// `"nn"` or `"lwr"` (default `"nn"`).
    pub model: ModelChoice,
    /// The task's flow-control strategies (default `["tip"]`): with `"shake"` a fifth
    /// model (sub-process 4) learns shaking; both strategies' samples train the one
    /// flow-to-amounts model (3).
    pub strategies: Vec<tasklevel_task::Strategy>,
    /// NN base settings: `"paper"`, `"adam"`, `"fast"` or `"online"` (default `"fast"`).
    pub nn_preset: NnPreset,
    /// What the NN's error net is trained on, whatever the preset: `"in_sample"` (the
    /// paper), `"prequential"`, `"blend"` or `"cross_validated"` (default `"in_sample"`; see
    /// [`ErrorTargets`]).
    pub error_targets: ErrorTargets,
    /// How a Gaussian input is pushed through the NN: `"diagonal"` (the paper),
    /// `"linearized"`, `"low_rank"` or `"full_covariance"` (default `"diagonal"`; see
    /// [`PropagationMode`]).
    pub propagation: PropagationMode,
    /// The error net's part of the predicted covariance: `"at_mean"` (ΔF(μ)², the paper)
    /// or `"expected"` (default `"at_mean"`; see [`ErrorTerm`]).
    pub error_term: ErrorTerm,
    /// Hidden layer sizes overriding the preset's (default: the preset's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hidden: Option<Vec<usize>>,
    /// Mini-batch updates per retrain overriding the preset's, both nets (default: the
    /// preset's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_updates: Option<usize>,
    /// L2 penalty on the NN's weights (not biases), standardised units (default 0: none,
    /// the paper).
    pub weight_decay: f64,
    /// Weight β of over-predicted errors in the error net's asymmetric loss, relative
    /// to 1 for under-predicted ones (default: the preset's, 0.1 as in the paper; 1 is
    /// a symmetric loss).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_neg_weight: Option<f64>,
    /// A linear part under the NN's mean net, refit by ridge regression with this
    /// penalty (standardised units) at every retrain (default: none, the paper).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub linear_ridge: Option<f64>,
    /// Weight of the fold nets' disagreement (the jackknife variance of the fit) in the
    /// NN's predicted covariance; needs cross-validated error targets (default 0: off,
    /// the paper).
    pub disagreement: f64,
    /// How the NN's error net output becomes a standard deviation: "none" (as it is, the
    /// paper) or "gaussian" (divided by what the error loss learns of Gaussian
    /// residuals: the mean |e| = σ√(2/π) under a symmetric loss). Default "none".
    pub error_calibration: ErrorCalibration,
    /// A model is trained, and predictable, from this many samples on (default 3).
    pub min_samples: usize,
    /// Checkpoint a stage's model after every k-th retrain; 0 = only on a clean exit
    /// (default 1).
    pub checkpoint_every: u64,
    /// Every k episodes, keep the models as they are after the episode's last stage in
    /// `models/after-episode-<N>/` (what the planner held for episode N: a learning
    /// curve can be evaluated on held-out contexts afterwards); 0 = none (default).
    pub snapshot_every: u64,
    /// Retrain after every new sample (default true: the paper's protocol, and the model
    /// after k samples depends on those k samples only, so runs are bit-reproducible).
    /// When false, samples of one stage that are waiting together (free-running senders,
    /// catch-up after a restart) are added at once and trained once.
    pub train_every_sample: bool,
    /// Source id stamped on acks and model updates (default 0).
    pub source: u32,
    /// Model reuse: stages that learn from an earlier run's transitions before this
    /// run's own (default: none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prior: Option<PriorData>,
}

/// Transitions of an earlier run that chosen stages learn from before the run's own,
/// so a run can start with the models of sub-processes that did not change (the
/// material and the cups) and learn only the others.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorData {
    /// The earlier run's `transitions.log`, or its run directory. Read only, never
    /// changed.
    pub log: std::path::PathBuf,
    /// Stages (sub-process ids) whose models start from those transitions.
    pub stages: Vec<usize>,
    /// Shaking's flow-control model (id 4) also starts from the earlier run's tipping
    /// flow-control transitions (id 2), with the shake's actions at the middle of their
    /// bounds. Both strategies pour over the same lip, so where the flow crosses the
    /// receiver's rim plane follows the lip's place relative to the receiver the same
    /// way; the shake's own samples then teach how it differs (a tipped stream is thrown
    /// beyond the lip, a shaken one falls close under it and spreads with the stroke).
    /// Default false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub shake_from_tip: bool,
}

impl PriorData {
    /// The log file: `log` itself, or `log/transitions.log` when `log` is a directory.
    pub fn log_file(&self) -> std::path::PathBuf {
        if self.log.is_dir() {
            self.log.join(crate::transitions_log::LOG_FILE)
        } else {
            self.log.clone()
        }
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            feature_set: FeatureSet::Compact,
            model: ModelChoice::Nn,
            strategies: vec![tasklevel_task::Strategy::Tip],
            nn_preset: NnPreset::Fast,
            error_targets: DEFAULT_ERROR_TARGETS,
            propagation: PropagationMode::Diagonal,
            error_term: ErrorTerm::AtMean,
            hidden: None,
            max_updates: None,
            weight_decay: 0.0,
            error_neg_weight: None,
            linear_ridge: None,
            disagreement: 0.0,
            error_calibration: ErrorCalibration::None,
            min_samples: 3,
            checkpoint_every: 1,
            snapshot_every: 0,
            train_every_sample: true,
            source: 0,
            prior: None,
        }
    }
}

impl ProcessConfig for LearnerConfig {
    type Invalid = InvalidConfig;

    /// Checks the values, including that every stage's model can be built.
    fn validate(&self) -> Result<(), InvalidConfig> {
        let bad = |s: String| Err(InvalidConfig(s));
        if self.min_samples == 0 {
            return bad("min_samples must be at least 1".into());
        }
        if let Some(h) = &self.hidden
            && (h.is_empty() || h.contains(&0))
        {
            return bad(format!(
                "hidden must list at least one layer size > 0, got {h:?}"
            ));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad(format!(
                "weight_decay = {} (finite, >= 0)",
                self.weight_decay
            ));
        }
        if self.max_updates == Some(0) {
            return bad("max_updates must be at least 1".into());
        }
        if let Some(w) = self.error_neg_weight
            && !(w.is_finite() && w > 0.0)
        {
            return bad(format!("error_neg_weight must be finite and > 0, got {w}"));
        }
        if self.strategies.is_empty() {
            return bad("strategies = [] (at least one of \"tip\", \"shake\")".into());
        }
        if let Some(p) = &self.prior {
            let n = self.spec().stages.len();
            if p.stages.is_empty() {
                return bad("prior.stages is empty (list the stages that reuse the data)".into());
            }
            if let Some(s) = p.stages.iter().find(|&&s| s >= n) {
                return bad(format!("prior.stages: stage {s} does not exist (0..{n})"));
            }
            let mut sorted = p.stages.clone();
            sorted.sort_unstable();
            sorted.dedup();
            if sorted.len() != p.stages.len() {
                return bad(format!("prior.stages lists a stage twice: {:?}", p.stages));
            }
            if p.shake_from_tip && !self.strategies.contains(&tasklevel_task::Strategy::Shake) {
                return bad(
                    "prior.shake_from_tip = true needs \"shake\" in strategies (the task has no shaking model)"
                        .into(),
                );
            }
            let file = p.log_file();
            if !file.is_file() {
                return bad(format!(
                    "prior.log: no transition log at {}",
                    file.display()
                ));
            }
        }
        self.nn_config(0)
            .validate()
            .map_err(|e| InvalidConfig(e.to_string()))
    }
}

impl LearnerConfig {
    /// The task the models are for: its sub-processes' dims (bounds do not matter here).
    pub fn spec(&self) -> tasklevel_task::ChainSpec {
        tasklevel_task::chain_spec_with(
            self.feature_set,
            &tasklevel_task::ActionBounds::default(),
            &self.strategies,
        )
    }

    /// Seed of the model of `stage`: `seed·1000 + stage` (wrapping).
    pub fn model_seed(&self, stage: usize) -> u64 {
        self.seed.wrapping_mul(1000).wrapping_add(stage as u64)
    }

    /// The NN settings of `stage`'s model.
    pub fn nn_config(&self, stage: usize) -> NnConfig {
        let seed = self.model_seed(stage);
        let mut c = match self.nn_preset {
            NnPreset::Paper => NnConfig::paper(seed),
            NnPreset::Adam => NnConfig::adam(seed),
            NnPreset::Fast => NnConfig::fast(seed),
            NnPreset::Online => NnConfig::online(seed),
        };
        c.error_targets = self.error_targets;
        c.propagation = self.propagation;
        c.error_term = self.error_term;
        if let Some(h) = &self.hidden {
            c.hidden = h.clone();
        }
        if let Some(m) = self.max_updates {
            c.train_mean.max_updates = m;
            c.train_err.max_updates = m;
        }
        c.train_mean.weight_decay = self.weight_decay;
        c.train_err.weight_decay = self.weight_decay;
        if let Some(w) = self.error_neg_weight {
            c.error_neg_weight = w;
        }
        if self.linear_ridge.is_some() {
            c.linear_ridge = self.linear_ridge;
        }
        c.disagreement = self.disagreement;
        c.error_calibration = self.error_calibration;
        c.min_samples = self.min_samples;
        c
    }

    /// The LWR settings (every stage alike).
    pub fn lwr_config(&self) -> LwrConfig {
        LwrConfig {
            min_samples: self.min_samples,
            ..LwrConfig::default()
        }
    }

    /// One line describing the model settings, for logs and reports.
    pub fn describe_model(&self) -> String {
        match self.model {
            ModelChoice::Lwr => format!("lwr (min_samples {})", self.min_samples),
            ModelChoice::Nn => {
                let c = self.nn_config(0);
                format!(
                    "nn preset {} hidden {:?} error targets {} disagreement {} calibration {} \
                     propagation {:?} error term {:?} max_updates {} min_samples {} seed \
                     {}·1000+n",
                    self.nn_preset.name(),
                    c.hidden,
                    c.error_targets,
                    c.disagreement,
                    c.error_calibration,
                    c.propagation,
                    c.error_term,
                    c.train_mean.max_updates,
                    self.min_samples,
                    self.seed
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_unknown_keys_are_refused() {
        let d = LearnerConfig::default();
        let back = LearnerConfig::parse(&d.to_toml(), "defaults").expect("parses");
        assert_eq!(back, d);
        assert_eq!(LearnerConfig::parse("", "empty").expect("empty"), d);
        let err = LearnerConfig::parse("sede = 3\n", "typo").expect_err("unknown key");
        assert!(err.to_string().contains("sede"), "{err}");
    }

    #[test]
    fn launcher_keys_and_overrides_apply() {
        let c = LearnerConfig::parse(
            "seed = 7\nfeature_set = \"redundant\"\nmodel = \"lwr\"\nnn_preset = \"paper\"\n\
             hidden = [8, 4]\nmax_updates = 50\nmin_samples = 5\nerror_neg_weight = 1.0\nlinear_ridge = 0.5\n\
             error_targets = \"cross_validated\"\ndisagreement = 2.0\n",
            "t",
        )
        .expect("parses");
        c.validate().expect("valid");
        assert_eq!(c.feature_set, FeatureSet::Redundant);
        assert_eq!(c.model, ModelChoice::Lwr);
        assert_eq!(c.model_seed(2), 7002);
        let nn = c.nn_config(3);
        assert_eq!(nn.seed, 7003);
        assert_eq!(nn.hidden, vec![8, 4]);
        assert_eq!(nn.train_mean.max_updates, 50);
        assert_eq!(nn.train_err.max_updates, 50);
        assert_eq!(nn.min_samples, 5);
        assert_eq!(nn.error_neg_weight, 1.0);
        assert_eq!(nn.linear_ridge, Some(0.5));
        assert_eq!(nn.disagreement, 2.0);
        let as_nn = LearnerConfig {
            model: ModelChoice::Nn,
            ..c.clone()
        };
        assert!(
            as_nn.describe_model().contains("disagreement 2"),
            "{}",
            as_nn.describe_model()
        );
        assert_eq!(c.lwr_config().min_samples, 5);
        // the preset's own values otherwise
        assert_eq!(
            LearnerConfig::default().nn_config(0).hidden,
            NnConfig::fast(0).hidden
        );
        assert_eq!(
            LearnerConfig::default().nn_config(0).error_neg_weight,
            NnConfig::fast(0).error_neg_weight
        );
    }

    #[test]
    fn every_preset_and_error_target_mode_is_selectable() {
        type Preset = fn(u64) -> NnConfig;
        let presets: [(&str, Preset); 4] = [
            ("paper", NnConfig::paper),
            ("adam", NnConfig::adam),
            ("fast", NnConfig::fast),
            ("online", NnConfig::online),
        ];
        for (name, preset) in presets {
            for mode in ErrorTargets::ALL {
                let text = format!(
                    "nn_preset = \"{name}\"\nerror_targets = \"{}\"\nseed = 2\n",
                    mode.name()
                );
                let c = LearnerConfig::parse(&text, "t").expect("parses");
                c.validate().expect("valid");
                assert_eq!(c.nn_preset.name(), name);
                let nn = c.nn_config(1);
                // the preset's settings, with the configured error targets
                let want = NnConfig {
                    error_targets: mode,
                    min_samples: c.min_samples,
                    ..preset(2001)
                };
                assert_eq!(nn, want, "{text}");
                assert!(c.describe_model().contains(mode.name()));
                assert_eq!(LearnerConfig::parse(&c.to_toml(), "back").expect("toml"), c);
            }
        }
        assert_eq!(
            LearnerConfig::default().error_targets,
            DEFAULT_ERROR_TARGETS
        );
        assert!(KEYS_HELP.contains(&format!(
            "error_targets = \"{}\"",
            DEFAULT_ERROR_TARGETS.name()
        )));
        for (bad, named) in [
            ("error_targets = \"kfold\"", "kfold"),
            ("error_targets = 1", "error_targets"),
            ("nn_preset = \"tiny\"", "tiny"),
        ] {
            let e = LearnerConfig::parse(bad, "t").expect_err(bad);
            let msg = format!("{e}: {:?}", std::error::Error::source(&e));
            assert!(msg.contains(named), "{bad}: {msg}");
        }
    }

    #[test]
    fn bad_values_are_refused() {
        for text in [
            "min_samples = 0",
            "hidden = []",
            "hidden = [4, 0]",
            "max_updates = 0",
            "error_neg_weight = 0.0",
            "error_neg_weight = -1.0",
            "error_neg_weight = nan",
            "linear_ridge = -1.0",
            "disagreement = -1.0",
            "error_targets = \"cross_validated\"\ndisagreement = inf",
            // the fold nets exist only with cross-validated error targets
            "disagreement = 1.0",
        ] {
            let c: LearnerConfig = toml::from_str(text).expect("parses");
            assert!(c.validate().is_err(), "{text} should be invalid");
            let e = LearnerConfig::parse(text, "t").expect_err("parse validates");
            assert!(
                matches!(e, tasklevel_process::config::ConfigError::Invalid { .. }),
                "{text}: {e}"
            );
        }
        assert!(LearnerConfig::parse("model = \"gp\"", "t").is_err());
    }
}
