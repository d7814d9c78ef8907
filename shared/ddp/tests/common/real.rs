//! Real-model fixtures (`tests/data/real/<name>/chain.toml`): chains of stage models a
//! learning run produced, real observed states, and the oracle's value for each state.
//!
//! A stage model maps `[x_n; a_n]` to the components of `x_{n+1}` it learns; the chain
//! wraps it in a [`CarriedModel`] that copies the others (the episode's context, …)
//! through, as the planner does (`PlannerCore::accept_model`), so the chain sees the
//! whole next state. Which components are learned and which carried comes from
//! `tasklevel_task::chain_spec` of the fixture's feature set. The end reward is the
//! planner's quadratic in `x4 = (poured / target, spill)` for the target of each state's
//! episode (`tasklevel_planner::planning::end_reward`).
#![allow(dead_code)]

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tasklevel_ddp::{
    Bounds, CarriedModel, Chain, EvalConfig, Evaluator, QuadraticReward, RefinedGrid,
};
use tasklevel_models::{AnyModel, NnConfig, OnlineModel, StochasticModel, StochasticNn};
use tasklevel_task::{ActionBounds, ChainSpec, FeatureSet, RewardWeights, chain_spec};

pub type Error = Box<dyn std::error::Error + Send + Sync>;

/// One fixture file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FixtureFile {
    /// Directory name.
    pub name: String,
    /// Where the models come from.
    pub source: Source,
    /// Dimensions of x0 … xN (those of `source.feature_set`).
    pub state_dims: Vec<usize>,
    /// Action bounds by stage.
    pub actions: Vec<ActionSpec>,
    /// The end reward's weights (the target is each state's).
    pub reward: RewardSpec,
    /// Stage model files in this directory (`stage-<n>.model`), or empty with `rebuild`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub model_files: Vec<String>,
    /// Rebuild the models by online training on recorded transitions instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rebuild: Option<Rebuild>,
    /// The oracle's settings.
    pub oracle: OracleSpec,
    /// Real states with the oracle's answer.
    pub states: Vec<StateFixture>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Source {
    /// The learning run directory the models come from.
    pub run: String,
    /// Learner NN preset, hidden layers and error targets of that run.
    pub preset: String,
    pub hidden: Vec<usize>,
    pub error_targets: String,
    /// The run's feature set (`tasklevel_task::FeatureSet` name): the state layout and
    /// which components each stage carries.
    pub feature_set: String,
    /// Episodes the models were trained on.
    pub episodes: usize,
}

impl Source {
    /// The net's size as `2x64`.
    pub fn net(&self) -> String {
        match self.hidden.as_slice() {
            [] => "linear".into(),
            [h, rest @ ..] if rest.iter().all(|r| r == h) => format!("{}x{h}", self.hidden.len()),
            hs => hs
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("-"),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    pub stage: usize,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

/// The end reward `R = −w_t target² (1 − x4[0])² − w_s x4[1]²` on stage `stage`
/// (`tasklevel_task::Reward::x4_weights`), with each state's target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardSpec {
    pub stage: usize,
    pub target_weight: f64,
    pub spill_weight: f64,
}

impl RewardSpec {
    /// The planner's end reward for `target`.
    pub fn quadratic(&self, target: f64) -> Result<QuadraticReward, Error> {
        let r = tasklevel_task::Reward {
            target,
            weights: RewardWeights {
                target_weight: self.target_weight,
                spill_weight: self.spill_weight,
            },
        };
        Ok(QuadraticReward::target(
            vec![1.0, 0.0],
            r.x4_weights().to_vec(),
        )?)
    }
}

/// The learner's online protocol on a recorded transition CSV (`learner --export`):
/// stage `n`'s model is a fresh NN with the settings `stages[n]` (the run's own, as its
/// checkpoints hold them), and each transition of the stage is added (its learned
/// components as the target) and trained on, in log order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rebuild {
    pub transitions: String,
    pub stages: Vec<NnConfig>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OracleSpec {
    pub grid: usize,
    pub cells: usize,
    pub points_per_dim: usize,
    pub levels: usize,
}

impl OracleSpec {
    pub fn default_spec() -> Self {
        let r = RefinedGrid::default();
        Self {
            grid: r.grid.points_per_dim,
            cells: r.cells,
            points_per_dim: r.points_per_dim,
            levels: r.levels,
        }
    }

    pub fn search(&self) -> RefinedGrid {
        RefinedGrid {
            grid: tasklevel_ddp::GridSearch::new(self.grid),
            cells: self.cells,
            points_per_dim: self.points_per_dim,
            levels: self.levels,
        }
    }
}

/// A real observed state and the oracle's best plan from it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateFixture {
    /// Episode of the run the state was observed in.
    pub episode: u64,
    /// Stage planned from.
    pub stage: usize,
    /// The episode's target (its context's, a component of `x`): the reward's.
    pub target: f64,
    pub x: Vec<f64>,
    /// Best `J` of the coarse grid and of the refined oracle.
    pub j_grid: f64,
    pub j_ref: f64,
    /// The oracle's plan (flat parameters of stages `stage..N`).
    pub plan_ref: Vec<f64>,
    /// Strict local maxima of `J` on the coarse grid.
    pub strict_maxima: usize,
}

/// A loaded fixture: its file and the chain of each target its states have.
#[derive(Debug, Clone)]
pub struct RealFixture {
    pub dir: PathBuf,
    pub file: FixtureFile,
    /// `(target, chain)` for every distinct target of the states.
    pub chains: Vec<(f64, Chain)>,
}

/// `tests/data/real` of this crate, or the directory `TASKLEVEL_DDP_FIXTURES` names
/// (fixtures kept outside the repository, e.g. a held-out set).
pub fn fixtures_root() -> PathBuf {
    match std::env::var_os("TASKLEVEL_DDP_FIXTURES") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/real"),
    }
}

/// The fixture directories (every subdirectory holding a `chain.toml`), sorted.
pub fn fixture_dirs() -> Result<Vec<PathBuf>, Error> {
    let mut dirs = Vec::new();
    for e in std::fs::read_dir(fixtures_root())? {
        let p = e?.path();
        if p.join("chain.toml").is_file() {
            dirs.push(p);
        }
    }
    dirs.sort();
    Ok(dirs)
}

impl FixtureFile {
    pub fn read(dir: &Path) -> Result<Self, Error> {
        let path = dir.join("chain.toml");
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()).into())
    }

    pub fn write(&self, dir: &Path, header: &str) -> Result<(), Error> {
        let text = format!("{header}{}", toml::to_string(self)?);
        std::fs::write(dir.join("chain.toml"), text)?;
        Ok(())
    }

    /// Whether the models are rebuilt by training.
    pub fn is_rebuilt(&self) -> bool {
        self.rebuild.is_some()
    }

    /// The feature set.
    pub fn feature_set(&self) -> Result<FeatureSet, Error> {
        Ok(self.source.feature_set.parse::<FeatureSet>()?)
    }

    /// The chain of the feature set (its carried and learned components; the bounds
    /// are the file's `actions`), checked against `state_dims`.
    pub fn spec(&self) -> Result<ChainSpec, Error> {
        let spec = chain_spec(self.feature_set()?, &ActionBounds::default());
        if spec.state_dims != self.state_dims {
            return Err(format!(
                "{}: state_dims {:?}, the {} feature set has {:?}",
                self.name, self.state_dims, self.source.feature_set, spec.state_dims
            )
            .into());
        }
        Ok(spec)
    }
}

impl RealFixture {
    /// Loads `dir/chain.toml` and its models (rebuilt by training when the fixture
    /// says so).
    pub fn load(dir: &Path) -> Result<Self, Error> {
        let file = FixtureFile::read(dir)?;
        let models = match &file.rebuild {
            Some(_) => rebuilt_models(dir, &file)?
                .into_iter()
                .map(|m| Arc::new(m) as Arc<dyn StochasticModel>)
                .collect(),
            None => file
                .model_files
                .iter()
                .map(|f| load_model(&dir.join(f)))
                .collect::<Result<_, _>>()?,
        };
        Self::with_models(dir, file, models)
    }

    /// The fixture `file` of `dir` with the stage models `models` (what they learn).
    pub fn with_models(
        dir: &Path,
        file: FixtureFile,
        models: Vec<Arc<dyn StochasticModel>>,
    ) -> Result<Self, Error> {
        let models = carried_models(&file, models)?;
        let mut chains: Vec<(f64, Chain)> = Vec::new();
        for s in &file.states {
            if !chains
                .iter()
                .any(|(t, _)| t.to_bits() == s.target.to_bits())
            {
                chains.push((s.target, build_chain(&file, &models, s.target)?));
            }
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            file,
            chains,
        })
    }

    /// The chain that plans from `s` (its episode's reward).
    pub fn chain(&self, s: &StateFixture) -> &Chain {
        self.chains
            .iter()
            .find(|(t, _)| t.to_bits() == s.target.to_bits())
            .map(|(_, c)| c)
            .expect("a chain for every state's target")
    }

    /// An evaluator of the default objective from state `s`.
    pub fn evaluator(&self, s: &StateFixture) -> Result<Evaluator<'_>, Error> {
        Ok(Evaluator::new(
            self.chain(s),
            s.stage,
            &s.x,
            EvalConfig::default(),
        )?)
    }

    /// Re-evaluates the oracle's plan of `s`: the fixture still describes these models
    /// when this equals `j_ref` (up to rounding of the kernels).
    pub fn check_oracle(&self, s: &StateFixture) -> Result<f64, Error> {
        let ev = self.evaluator(s)?;
        let p = DMatrix::from_column_slice(s.plan_ref.len(), 1, &s.plan_ref);
        let j = ev.evaluate(&p)?.value[0];
        let tol = 1e-9 * (1.0 + s.j_ref.abs());
        if (j - s.j_ref).abs() > tol {
            return Err(format!(
                "{} episode {} stage {}: the oracle plan evaluates to {j}, the fixture says {}; \
                 the models changed: regenerate the fixtures (tests/data/real/README.md)",
                self.file.name, s.episode, s.stage, s.j_ref
            )
            .into());
        }
        Ok(j)
    }
}

/// Every fixture, loaded in parallel (rebuilding models trains them).
pub fn load_all() -> Result<Vec<RealFixture>, Error> {
    let dirs = fixture_dirs()?;
    std::thread::scope(|scope| {
        let handles: Vec<_> = dirs
            .iter()
            .map(|d| scope.spawn(move || RealFixture::load(d)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| Error::from("a fixture's loading thread panicked"))?
            })
            .collect()
    })
}

pub fn load_model(path: &Path) -> Result<Arc<dyn StochasticModel>, Error> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let m = AnyModel::from_bytes(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(match m {
        AnyModel::Nn(m) => Arc::new(*m),
        AnyModel::Lwr(m) => Arc::new(m),
    })
}

/// Each stage's learned model with the components its stage carries through, as the
/// planner wraps them.
pub fn carried_models(
    file: &FixtureFile,
    models: Vec<Arc<dyn StochasticModel>>,
) -> Result<Vec<Arc<dyn StochasticModel>>, Error> {
    let spec = file.spec()?;
    if models.len() != spec.stages.len() {
        return Err(format!(
            "{}: {} stage models, the chain has {} stages",
            file.name,
            models.len(),
            spec.stages.len()
        )
        .into());
    }
    models
        .into_iter()
        .zip(&spec.stages)
        .enumerate()
        .map(|(n, (m, stage))| {
            let c = CarriedModel::new(
                m,
                stage.output_dim,
                stage.learned.clone(),
                stage.carried.clone(),
            )
            .map_err(|e| format!("{} stage {n}: {e}", file.name))?;
            Ok(Arc::new(c) as Arc<dyn StochasticModel>)
        })
        .collect()
}

fn build_chain(
    file: &FixtureFile,
    models: &[Arc<dyn StochasticModel>],
    target: f64,
) -> Result<Chain, Error> {
    let mut b = Chain::builder(file.state_dims.clone());
    for (n, m) in models.iter().enumerate() {
        b = b.model(n, m.clone());
    }
    for a in &file.actions {
        b = b.action(a.stage, Bounds::new(a.lower.clone(), a.upper.clone())?);
    }
    let r = file.reward.quadratic(target)?;
    Ok(b.reward(file.reward.stage, Arc::new(r)).build()?)
}

/// One row of a transition CSV: stage, state `x_n`, action `a_n`, next state `x_{n+1}`.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub episode: u64,
    pub stage: usize,
    pub x: Vec<f64>,
    pub a: Vec<f64>,
    pub y: Vec<f64>,
}

impl Sample {
    /// The model input `[x; a]`.
    pub fn input(&self) -> Vec<f64> {
        let mut v = self.x.clone();
        v.extend_from_slice(&self.a);
        v
    }
}

/// The samples of a `learner --export` CSV in file order (episode, stage and the `x`,
/// `a`, `y` columns; empty cells are absent values).
pub fn read_transitions(path: &Path) -> Result<Vec<Sample>, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let head: Vec<&str> = lines
        .next()
        .ok_or("empty transition CSV")?
        .split(',')
        .collect();
    let col = |name: &str| head.iter().position(|h| *h == name);
    let cols = |p: char| -> Vec<usize> {
        (0..head.len())
            .filter(|&i| head[i].starts_with(p) && head[i][1..].parse::<usize>().is_ok())
            .collect()
    };
    let (episode_col, stage_col) = (
        col("episode").ok_or("no episode column")?,
        col("stage").ok_or("no stage column")?,
    );
    let (xs, as_, ys) = (cols('x'), cols('a'), cols('y'));
    let mut out = Vec::new();
    for (k, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        let take = |idx: &[usize]| -> Result<Vec<f64>, Error> {
            let mut v = Vec::new();
            for &i in idx {
                match cells.get(i).copied().unwrap_or("") {
                    "" => {}
                    s => v.push(
                        s.parse::<f64>()
                            .map_err(|e| format!("row {k}: {s:?}: {e}"))?,
                    ),
                }
            }
            Ok(v)
        };
        let cell = |i: usize| cells.get(i).copied().unwrap_or("");
        out.push(Sample {
            episode: cell(episode_col).parse()?,
            stage: cell(stage_col).parse()?,
            x: take(&xs)?,
            a: take(&as_)?,
            y: take(&ys)?,
        });
    }
    Ok(out)
}

/// The stage models of a `rebuild` fixture, trained as the learner trains them (its
/// `learn`: add the transition's learned components, retrain), one thread per stage.
pub fn rebuilt_models(dir: &Path, file: &FixtureFile) -> Result<Vec<StochasticNn>, Error> {
    let r = file.rebuild.as_ref().ok_or("the fixture has model files")?;
    let spec = file.spec()?;
    if r.stages.len() != spec.stages.len() {
        return Err(format!(
            "{}: {} stage configs, the chain has {} stages",
            file.name,
            r.stages.len(),
            spec.stages.len()
        )
        .into());
    }
    let samples = read_transitions(&dir.join(&r.transitions))?;
    let train = |n: usize| -> Result<StochasticNn, Error> {
        let stage = &spec.stages[n];
        let (din, dout) = stage.model_dims();
        let mut nn = StochasticNn::new(din, dout, r.stages[n].clone())?;
        for s in samples.iter().filter(|s| s.stage == n) {
            nn.add_sample(&s.input(), &stage.learned_part(&s.y))?;
            nn.retrain()?;
        }
        Ok(nn)
    };
    let train = &train;
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..spec.stages.len())
            .map(|n| scope.spawn(move || train(n)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| Error::from("a training thread panicked"))?
            })
            .collect()
    })
}
