//! Real-model fixtures (`tests/data/real/<name>/chain.toml`): chains of stage models a
//! learning run produced, real observed states, and the oracle's value for each state.
#![allow(dead_code)]

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tasklevel_ddp::{Bounds, Chain, EvalConfig, Evaluator, QuadraticReward, RefinedGrid};
use tasklevel_models::{AnyModel, NnConfig, OnlineModel, StochasticModel, StochasticNn};

pub type Error = Box<dyn std::error::Error + Send + Sync>;

/// One fixture file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FixtureFile {
    /// Directory name.
    pub name: String,
    /// Where the models come from.
    pub source: Source,
    /// Dimensions of x0 … xN.
    pub state_dims: Vec<usize>,
    /// Action bounds by stage.
    pub actions: Vec<ActionSpec>,
    /// The end reward `−Σ weight_i (x_i − target_i)²`.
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
    /// Learner NN preset and error targets of that run.
    pub preset: String,
    pub error_targets: String,
    pub feature_set: String,
    /// Episodes the models were trained on.
    pub episodes: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    pub stage: usize,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardSpec {
    pub stage: usize,
    pub target: Vec<f64>,
    pub weight: Vec<f64>,
}

/// The learner's online protocol on a recorded transition CSV (`learner --export`):
/// every stage model is a fresh NN of `preset` seeded `seed·1000 + n`, and each sample
/// is added and trained on in log order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rebuild {
    pub transitions: String,
    pub seed: u64,
    pub min_samples: usize,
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
    pub x: Vec<f64>,
    /// Best `J` of the coarse grid and of the refined oracle.
    pub j_grid: f64,
    pub j_ref: f64,
    /// The oracle's plan (flat parameters of stages `stage..N`).
    pub plan_ref: Vec<f64>,
    /// Strict local maxima of `J` on the coarse grid.
    pub strict_maxima: usize,
}

/// A loaded fixture: its file and the chain built from it.
#[derive(Debug, Clone)]
pub struct RealFixture {
    pub dir: PathBuf,
    pub file: FixtureFile,
    pub chain: Chain,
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

    /// Whether the models are rebuilt by training (slow for large nets).
    pub fn is_rebuilt(&self) -> bool {
        self.rebuild.is_some()
    }
}

impl RealFixture {
    /// Loads `dir/chain.toml` and its models.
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
        let chain = build_chain(&file, models)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            file,
            chain,
        })
    }

    /// An evaluator of the default objective from state `s`.
    pub fn evaluator(&self, s: &StateFixture) -> Result<Evaluator<'_>, Error> {
        Ok(Evaluator::new(
            &self.chain,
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

/// Every fixture (the rebuilt ones only with `with_rebuilt`).
pub fn load_all(with_rebuilt: bool) -> Result<Vec<RealFixture>, Error> {
    let mut out = Vec::new();
    for d in fixture_dirs()? {
        if with_rebuilt || !FixtureFile::read(&d)?.is_rebuilt() {
            out.push(RealFixture::load(&d)?);
        }
    }
    Ok(out)
}

pub fn load_model(path: &Path) -> Result<Arc<dyn StochasticModel>, Error> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let m = AnyModel::from_bytes(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(match m {
        AnyModel::Nn(m) => Arc::new(*m),
        AnyModel::Lwr(m) => Arc::new(m),
    })
}

fn build_chain(file: &FixtureFile, models: Vec<Arc<dyn StochasticModel>>) -> Result<Chain, Error> {
    let mut b = Chain::builder(file.state_dims.clone());
    for (n, m) in models.into_iter().enumerate() {
        b = b.model(n, m);
    }
    for a in &file.actions {
        b = b.action(a.stage, Bounds::new(a.lower.clone(), a.upper.clone())?);
    }
    let r = QuadraticReward::target(file.reward.target.clone(), file.reward.weight.clone())?;
    Ok(b.reward(file.reward.stage, Arc::new(r)).build()?)
}

/// The NN settings of stage `n` as the learner makes them.
pub fn nn_config(
    preset: &str,
    error_targets: &str,
    seed: u64,
    min_samples: usize,
) -> Result<NnConfig, Error> {
    let mut c = match preset {
        "paper" => NnConfig::paper(seed),
        "adam" => NnConfig::adam(seed),
        "fast" => NnConfig::fast(seed),
        "online" => NnConfig::online(seed),
        other => return Err(format!("unknown NN preset {other:?}").into()),
    };
    c.error_targets = error_targets.parse()?;
    c.min_samples = min_samples;
    Ok(c)
}

/// One row of a transition CSV: stage, input `[x; a]`, output `y`.
pub type Sample = (usize, Vec<f64>, Vec<f64>);

/// The samples of a `learner --export` CSV in file order (episode, stage and the `x`,
/// `a`, `y` columns; empty cells are absent values), with the episode of each.
pub fn read_transitions(path: &Path) -> Result<Vec<(u64, Sample)>, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let head: Vec<&str> = lines
        .next()
        .ok_or("empty transition CSV")?
        .split(',')
        .collect();
    let cols = |p: char| -> Vec<usize> {
        (0..head.len())
            .filter(|&i| head[i].starts_with(p) && head[i][1..].parse::<usize>().is_ok())
            .collect()
    };
    let (xs, as_, ys) = (cols('x'), cols('a'), cols('y'));
    let mut out = Vec::new();
    for (k, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        let num = |i: usize| -> Result<Option<f64>, Error> {
            match cells.get(i).copied().unwrap_or("") {
                "" => Ok(None),
                s => Ok(Some(
                    s.parse::<f64>()
                        .map_err(|e| format!("row {k}: {s:?}: {e}"))?,
                )),
            }
        };
        let take = |idx: &[usize]| -> Result<Vec<f64>, Error> {
            let mut v = Vec::new();
            for &i in idx {
                if let Some(x) = num(i)? {
                    v.push(x);
                }
            }
            Ok(v)
        };
        let episode: u64 = cells.first().ok_or("no episode")?.parse()?;
        let stage: usize = cells.get(1).ok_or("no stage")?.parse()?;
        let mut input = take(&xs)?;
        input.extend(take(&as_)?);
        out.push((episode, (stage, input, take(&ys)?)));
    }
    Ok(out)
}

/// The stage models of a `rebuild` fixture, trained as the learner trains them (one
/// thread per stage: the trainings are independent).
pub fn rebuilt_models(dir: &Path, file: &FixtureFile) -> Result<Vec<StochasticNn>, Error> {
    let r = file.rebuild.as_ref().ok_or("the fixture has model files")?;
    let samples = read_transitions(&dir.join(&r.transitions))?;
    let train = |n: usize| -> Result<StochasticNn, Error> {
        let da = file
            .actions
            .iter()
            .find(|a| a.stage == n)
            .map_or(0, |a| a.lower.len());
        let (din, dout) = (file.state_dims[n] + da, file.state_dims[n + 1]);
        let seed = r.seed * 1000 + n as u64;
        let cfg = nn_config(
            &file.source.preset,
            &file.source.error_targets,
            seed,
            r.min_samples,
        )?;
        let mut nn = StochasticNn::new(din, dout, cfg)?;
        for (_, (stage, x, y)) in &samples {
            if *stage == n {
                nn.update(x, y)?;
            }
        }
        Ok(nn)
    };
    let train = &train;
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..file.state_dims.len() - 1)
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
