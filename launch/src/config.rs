//! The launch file: the run's settings and one table per process.
//!
//! ```toml
//! [run]
//! name = "default"       # run directory name prefix (default "run")
//! runs_dir = "runs"      # where run directories go (default "runs")
//! seed = 1               # every random source of the run derives from it (default 1)
//! episodes = 60          # episodes the simulator runs (default 60)
//! feature_set = "compact" # "compact" (10,11,13,7,2), "compact_collision" (10,11,14,7,2) or "redundant" (20,21,24,7,2)
//! model = "nn"           # "nn" or "lwr"
//! target = 0.5           # target poured fraction
//! target_changes = [{ from_episode = 40, target = 0.3 }]
//!                        # the target from given episodes on (default none; simulator only)
//! reward = { target_weight = 100.0, spill_weight = 1.0 }
//!                        # R = -target_weight (target - poured)^2 - spill_weight (10 spilled)^2
//! reward_changes = [{ from_episode = 60, spill_weight = 4.0 }]
//!                        # new weights from given episodes on (default none; simulator only)
//! evaluate = { every = 20, contexts = 20, seed = 1000000 }
//!                        # after the run, plan with the models after every 20 episodes on
//!                        # 20 held-out contexts (heldout.csv; default none)
//! lock_step = true       # planner waits for models trained on every sample sent
//! simulators = 1         # free-running simulators feeding the learner (default 1;
//!                        # more than 1 needs lock_step = false)
//! bounds = { grasp = [0.0, 1.0], pour_x = [-0.15, 0.15], pour_z = [0.0, 0.16] }
//!                        # action bounds (the task's defaults), for simulator and planner
//!                        # (shake_amplitude, shake_frequency: shaking's)
//! strategies = ["tip"]   # flow-control strategies: "tip", "shake"; with both the planner
//!                        # plans each branch and takes the better (default ["tip"])
//! max_restarts = 3       # per process, then the run is aborted
//! processes = ["learner", "planner", "simulator"]
//!
//! [simulator]            # the simulator's own config keys (see its --help)
//! particles = 100
//! [learner]              # the learner's own config keys
//! prior = { log = "runs/earlier/transitions.log", stages = [2, 3] }
//!                        # model reuse (a path relative to this file)
//! [planner]              # the planner's own config keys
//! ```
//!
//! The launcher writes each process table to `<run dir>/<process>.toml` with the run-level
//! keys it owns (seed, episodes, feature_set, model, target, target_changes, reward,
//! reward_changes, lock_step, bounds, strategies)
//! filled in, and
//! starts the process with `--config` on that file. A run-level key repeated in a process
//! table is an error (one place decides it).

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tasklevel_process::ProcessConfig;

/// Processes the launcher knows how to start; the episode source is the one whose
/// clean exit ends the run.
pub const KNOWN_PROCESSES: [&str; 4] = ["learner", "planner", "simulator", "bridge"];

/// Most simulators of one run: one learner acks at most this many sources.
pub const MAX_SIMULATORS: u32 = tasklevel_msgs::MAX_ACK_SOURCES as u32;

/// Seeds of two simulators of a run lie this far apart (episode k of a simulator uses
/// its seed + k, so their episodes never share a seed).
pub const SIMULATOR_SEED_STRIDE: u64 = 1_000_000;

/// The process name of simulator `source` (1-based): `simulator`, `simulator-2`, ...
pub fn simulator_name(source: u32) -> String {
    if source <= 1 {
        "simulator".into()
    } else {
        format!("simulator-{source}")
    }
}

/// `name` as kind and instance number: `simulator-3` is ("simulator", 3), every other
/// name (`simulator`, `learner`, `bridge`) is itself with 1.
fn kind_and_number(name: &str) -> (&str, u32) {
    match name.split_once('-').map(|(k, n)| (k, n.parse::<u32>())) {
        Some((kind, Ok(n))) => (kind, n),
        _ => (name, 1),
    }
}

/// The kind (binary) of process `name`: `simulator-3` is a simulator.
pub fn process_kind(name: &str) -> &str {
    kind_and_number(name).0
}

/// The source id of an episode source process (`simulator` and `bridge` are 1,
/// `simulator-<s>` is s).
pub fn source_id(name: &str) -> u32 {
    kind_and_number(name).1
}

/// The `[run]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSettings {
    /// Prefix of the run directory's name (letters, digits, '-', '_', '.'; default "run").
    pub name: String,
    /// Where run directories are made (default "runs", relative to the working directory).
    pub runs_dir: PathBuf,
    /// The run seed every random source derives from (default 1).
    pub seed: u64,
    /// Episodes the episode source runs (default 60; at least 1).
    pub episodes: u64,
    /// State features, "compact", "compact_collision" or "redundant" (default "compact").
    #[serde(deserialize_with = "feature_set_named")]
    pub feature_set: tasklevel_task::FeatureSet,
    /// Model of every stage, "nn" or "lwr" (default "nn").
    #[serde(deserialize_with = "model_named")]
    pub model: tasklevel_learner::ModelChoice,
    /// Target poured fraction of the reward, in [0, 1] (default 0.5).
    pub target: f64,
    /// The target from given episodes on (the models are not reset: the reward changes,
    /// the sub-processes do not).
    pub target_changes: Vec<tasklevel_task::TargetChange>,
    /// Weights of the end reward (default target_weight 100, spill_weight 1).
    pub reward: tasklevel_task::RewardWeights,
    /// The reward's weights from given episodes on (the models are not reset).
    pub reward_changes: Vec<tasklevel_task::WeightChange>,
    /// After the run, the models after every `every` episodes plan on held-out contexts
    /// (`launcher evaluate`): `heldout.csv` and `heldout-summary.csv` in the run
    /// directory, the learner keeping the snapshots (default: none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub evaluate: Option<HeldOutSettings>,
    /// The planner answers only with models trained on every sample sent (default true:
    /// runs are reproducible).
    pub lock_step: bool,
    /// Action bounds: the simulator clamps to them, the planner plans inside them.
    pub bounds: tasklevel_task::ActionBounds,
    /// The flow-control strategies of the task (default ["tip"]): the simulator can
    /// carry them out, the learner has a model for each, the planner plans every branch
    /// and answers with the best.
    pub strategies: Vec<tasklevel_task::Strategy>,
    /// Simulators feeding one learner and one planner (default 1; at most
    /// [`MAX_SIMULATORS`]). Simulator `s` (1-based) is process `simulator` for s = 1 and
    /// `simulator-<s>` after, with source id `s`, seed `seed + (s − 1)·10⁶` and its share
    /// of `episodes`. More than one needs `lock_step = false`.
    pub simulators: u32,
    /// Restarts allowed per process before the run is aborted (default 3).
    pub max_restarts: u32,
    /// Processes to start, in order; exactly one of simulator or bridge (default
    /// learner, planner, simulator).
    pub processes: Vec<String>,
}

impl RunSettings {
    /// The run's task: its sub-processes (with shaking when `strategies` has it).
    pub fn spec(&self) -> tasklevel_task::ChainSpec {
        tasklevel_task::chain_spec_with(self.feature_set, &self.bounds, &self.strategies)
    }
}

impl Default for RunSettings {
    fn default() -> Self {
        Self {
            name: "run".into(),
            runs_dir: "runs".into(),
            seed: 1,
            episodes: 60,
            feature_set: tasklevel_task::FeatureSet::Compact,
            model: tasklevel_learner::ModelChoice::Nn,
            target: 0.5,
            target_changes: Vec::new(),
            reward: tasklevel_task::RewardWeights::default(),
            reward_changes: Vec::new(),
            evaluate: None,
            lock_step: true,
            bounds: tasklevel_task::ActionBounds::default(),
            strategies: vec![tasklevel_task::Strategy::Tip],
            simulators: 1,
            max_restarts: 3,
            processes: vec!["learner".into(), "planner".into(), "simulator".into()],
        }
    }
}

/// `[run] evaluate`: the held-out evaluation of a run's learning curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HeldOutSettings {
    /// Evaluate the models after every this many episodes, and the final ones (default:
    /// 0 = the final ones only).
    pub every: u64,
    /// Held-out contexts per evaluation (default 20).
    pub contexts: u64,
    /// Seed of context 0 (default 1000000; context k is the one a standalone simulator
    /// with seed + k draws for its episode 0).
    pub seed: u64,
}

impl Default for HeldOutSettings {
    fn default() -> Self {
        Self {
            every: 0,
            contexts: 20,
            seed: crate::evaluate::HELD_OUT_SEED,
        }
    }
}

impl HeldOutSettings {
    /// The episode counts after which the models are evaluated for a run of `episodes`.
    pub fn points(&self, episodes: u64) -> Vec<u64> {
        let mut v: Vec<u64> = match self.every {
            0 => Vec::new(),
            k => (1..).map(|i| i * k).take_while(|&n| n < episodes).collect(),
        };
        v.push(episodes);
        v
    }
}

/// Reads `s` as a value of a config-name enum (its lowercase serde names, the same rules
/// as a process config), so `--feature-set` accepts exactly what `[run] feature_set` does.
pub(crate) fn parse_name<T: serde::de::DeserializeOwned>(
    s: &str,
) -> Result<T, serde::de::value::Error> {
    use serde::de::IntoDeserializer;
    T::deserialize(s.into_deserializer())
}

/// Deserialises `key` of `[run]` as a config-name enum; a name it does not know is an
/// error quoting it (`model "gp": unknown variant ...`).
fn enum_named<'de, D, T>(d: D, key: &str) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::de::DeserializeOwned,
{
    let s = String::deserialize(d)?;
    parse_name(&s).map_err(|e| serde::de::Error::custom(format!("{key} {s:?}: {e}")))
}

fn feature_set_named<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<tasklevel_task::FeatureSet, D::Error> {
    enum_named(d, "feature_set")
}

fn model_named<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<tasklevel_learner::ModelChoice, D::Error> {
    enum_named(d, "model")
}

/// A parsed launch file.
#[derive(Debug, Clone, PartialEq)]
pub struct LaunchFile {
    /// The `[run]` table.
    pub run: RunSettings,
    /// The process tables as written (run-level keys not yet filled in).
    pub raw: std::collections::BTreeMap<String, toml::Table>,
    /// Where the file came from, for errors.
    pub origin: String,
    /// The `[hosts.<name>]` tables (empty: every process on this host).
    pub hosts: std::collections::BTreeMap<String, crate::hosts::HostSettings>,
    /// The host this launcher runs the part of (`--host`; `None` without `[hosts]`).
    pub host: Option<String>,
}

/// The bounds as the `[bounds]` table of a process config.
fn bounds_table(b: &tasklevel_task::ActionBounds) -> toml::Value {
    let pair = |[lo, hi]: [f64; 2]| toml::Value::Array(vec![lo.into(), hi.into()]);
    toml::Value::Table(toml::Table::from_iter([
        ("grasp".to_string(), pair(b.grasp)),
        ("pour_x".to_string(), pair(b.pour_x)),
        ("pour_z".to_string(), pair(b.pour_z)),
        ("shake_amplitude".to_string(), pair(b.shake_amplitude)),
        ("shake_frequency".to_string(), pair(b.shake_frequency)),
    ]))
}

/// Keys of process tables that hold a path, as (process, key path). A relative path is
/// relative to the file that sets it, whatever the working directory of the process.
const PATH_KEYS: &[(&str, &[&str])] = &[("learner", &["prior", "log"])];

/// Makes the relative paths of `process`'s table (the learner's `prior.log`) absolute against
/// `dir`, the directory of the file the table was written in.
pub fn absolutize_paths(process: &str, table: &mut toml::Table, dir: &Path) -> Result<()> {
    for (_, keys) in PATH_KEYS.iter().filter(|(p, _)| *p == process) {
        let Some((last, parents)) = keys.split_last() else {
            continue;
        };
        let mut t = &mut *table;
        for k in parents {
            match t.get_mut(*k) {
                Some(toml::Value::Table(inner)) => t = inner,
                _ => return Ok(()),
            }
        }
        if let Some(toml::Value::String(path)) = t.get_mut(*last)
            && Path::new(path.as_str()).is_relative()
        {
            let joined = std::path::absolute(dir.join(path.as_str()))
                .with_context(|| format!("[{process}] {}: resolving {path:?}", keys.join(".")))?;
            *path = joined.display().to_string();
        }
    }
    Ok(())
}

/// Parses and validates `text` as the config file of `process` with that process's own
/// rules (`origin` names it in errors).
pub fn check_process_config(process: &str, text: &str, origin: &str) -> Result<()> {
    match process {
        "simulator" => tasklevel_simulator::SimConfig::parse(text, origin)
            .map(drop)
            .map_err(Into::into),
        "learner" => tasklevel_learner::LearnerConfig::parse(text, origin)
            .map(drop)
            .map_err(Into::into),
        "planner" => tasklevel_planner::config::PlannerConfig::parse(text, origin)
            .map(drop)
            .map_err(Into::into),
        "bridge" => tasklevel_bridge::config::BridgeConfig::parse(text, origin)
            .map(drop)
            .map_err(Into::into),
        "tunnel" => tasklevel_tunnel::TunnelConfig::parse(text, origin)
            .map(drop)
            .map_err(Into::into),
        other => bail!("no config rules for process {other:?}"),
    }
}

/// Which run-level keys go to which process.
fn owned_keys(process: &str) -> &'static [&'static str] {
    match process {
        "simulator" => &[
            "seed",
            "episodes",
            "feature_set",
            "target",
            "target_changes",
            "reward",
            "reward_changes",
            "bounds",
            "strategies",
        ],
        "bridge" => &[
            "seed",
            "episodes",
            "feature_set",
            "target",
            "reward",
            "bounds",
            "strategies",
        ],
        "learner" => &["seed", "feature_set", "model", "strategies"],
        "planner" => &["seed", "feature_set", "lock_step", "bounds", "strategies"],
        _ => &[],
    }
}

/// `value` as TOML (the run's own validated settings always serialise).
fn serialized<T: Serialize>(value: &T) -> toml::Value {
    toml::Value::try_from(value).unwrap_or_else(|_| toml::Value::Table(toml::Table::new()))
}

fn target_changes_value(changes: &[tasklevel_task::TargetChange]) -> toml::Value {
    toml::Value::Array(
        changes
            .iter()
            .map(|c| {
                let mut t = toml::Table::new();
                t.insert(
                    "from_episode".into(),
                    toml::Value::Integer(c.from_episode as i64),
                );
                t.insert("target".into(), toml::Value::Float(c.target));
                toml::Value::Table(t)
            })
            .collect(),
    )
}

impl LaunchFile {
    /// Parses `text`; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let mut table: toml::Table =
            toml::from_str(text).with_context(|| format!("{origin}: not valid TOML"))?;
        let run: RunSettings = match table.remove("run") {
            Some(v) => v
                .try_into()
                .with_context(|| format!("{origin}: in [run]"))?,
            None => RunSettings::default(),
        };
        let hosts = match table.remove("hosts") {
            Some(v) => v
                .try_into()
                .with_context(|| format!("{origin}: in [hosts]"))?,
            None => Default::default(),
        };
        let mut raw = std::collections::BTreeMap::new();
        for (key, value) in table {
            if !KNOWN_PROCESSES.contains(&key.as_str()) {
                bail!(
                    "{origin}: unknown table [{key}] (known: [run], [hosts], {})",
                    KNOWN_PROCESSES.map(|p| format!("[{p}]")).join(", ")
                );
            }
            match value {
                toml::Value::Table(t) => {
                    raw.insert(key, t);
                }
                _ => bail!("{origin}: [{key}] must be a table"),
            }
        }
        let file = Self {
            run,
            raw,
            origin: origin.to_string(),
            hosts,
            host: None,
        };
        file.validate()?;
        Ok(file)
    }

    /// Checks the run settings (call again after changing them).
    pub fn validate(&self) -> Result<()> {
        let (origin, run) = (&self.origin, &self.run);
        if !is_plain_name(&run.name) {
            bail!(
                "{origin}: [run] name {:?} must be letters, digits, '-', '_' or '.' (it names the run directory)",
                run.name
            );
        }
        if run.processes.is_empty() {
            bail!("{origin}: [run] processes is empty");
        }
        for p in &run.processes {
            if !KNOWN_PROCESSES.contains(&p.as_str()) {
                bail!("{origin}: [run] processes names unknown process {p:?}");
            }
        }
        let sources = run
            .processes
            .iter()
            .filter(|p| *p == "simulator" || *p == "bridge")
            .count();
        if sources != 1 {
            bail!("{origin}: [run] processes must contain exactly one of simulator or bridge");
        }
        if run.strategies.is_empty() {
            bail!("{origin}: [run] strategies is empty (at least one of \"tip\", \"shake\")");
        }
        if !(1..=MAX_SIMULATORS).contains(&run.simulators) {
            bail!(
                "{origin}: [run] simulators must be 1 to {MAX_SIMULATORS}, not {}",
                run.simulators
            );
        }
        if run.simulators > 1 {
            if run.lock_step {
                bail!(
                    "{origin}: [run] simulators = {} needs lock_step = false (free-running: \
                     the planner answers with the models it has)",
                    run.simulators
                );
            }
            if !run.processes.iter().any(|p| p == "simulator") {
                bail!("{origin}: [run] simulators > 1 needs the simulator among the processes");
            }
            if run.episodes < run.simulators as u64 {
                bail!(
                    "{origin}: [run] episodes ({}) must be at least simulators ({})",
                    run.episodes,
                    run.simulators
                );
            }
        }
        if !(run.target.is_finite()
            && (tasklevel_task::reward::MIN_TARGET..=1.0).contains(&run.target))
        {
            bail!(
                "{origin}: [run] target {} is not a fraction in [0.05, 1]",
                run.target
            );
        }
        if run.episodes == 0 {
            bail!("{origin}: [run] episodes must be at least 1");
        }
        tasklevel_task::validate_target_changes(&run.target_changes)
            .map_err(|e| anyhow::anyhow!("{origin}: [run] {e}"))?;
        if !run.target_changes.is_empty() && run.processes.iter().any(|p| p == "bridge") {
            bail!("{origin}: [run] target_changes works with the simulator only");
        }
        tasklevel_task::validate_weight_changes(run.reward, &run.reward_changes)
            .map_err(|e| anyhow::anyhow!("{origin}: [run] {e}"))?;
        if let Some(h) = &run.evaluate {
            if h.contexts == 0 {
                bail!("{origin}: [run] evaluate.contexts must be at least 1");
            }
            if !run.processes.iter().any(|p| p == "simulator") || !self.hosts.is_empty() {
                bail!(
                    "{origin}: [run] evaluate needs the simulator on this host (it simulates \
                     the held-out contexts with the run's simulator.toml)"
                );
            }
            if self
                .raw
                .get("learner")
                .is_some_and(|t| t.contains_key("snapshot_every"))
            {
                bail!(
                    "{origin}: [learner] snapshot_every is set by [run] evaluate.every; set \
                     it there"
                );
            }
        }
        if !run.reward_changes.is_empty() && run.processes.iter().any(|p| p == "bridge") {
            bail!("{origin}: [run] reward_changes works with the simulator only");
        }
        run.bounds
            .validate()
            .map_err(|e| anyhow::anyhow!("{origin}: [run] {e}"))?;
        crate::hosts::validate(origin, &self.hosts, &run.processes)?;
        for (p, t) in &self.raw {
            for key in owned_keys(p) {
                if t.contains_key(*key) {
                    bail!("{origin}: set {key} in [run], not in [{p}]");
                }
            }
        }
        Ok(())
    }

    /// Makes this launcher run the part of `host` (`--host`): required when the file has
    /// `[hosts]`, refused when it has none.
    pub fn choose_host(&mut self, host: Option<&str>) -> Result<()> {
        let origin = &self.origin;
        let names = || self.hosts.keys().cloned().collect::<Vec<_>>().join(", ");
        match (host, self.hosts.is_empty()) {
            (None, false) => bail!(
                "{origin}: the run is spread over hosts {}: say which one this is with --host",
                names()
            ),
            (Some(h), true) => bail!("--host {h}: {origin} has no [hosts] tables"),
            (Some(h), false) if !self.hosts.contains_key(h) => {
                bail!(
                    "--host {h}: {origin} has no [hosts.{h}] (hosts: {})",
                    names()
                )
            }
            _ => {}
        }
        self.host = host.map(str::to_string);
        Ok(())
    }

    /// The Zenoh name of the run (`<name>-seed<seed>`): the hosts of a run agree on it.
    pub fn network_run_key(&self) -> String {
        format!("{}-seed{}", self.run.name, self.run.seed)
    }

    /// Whether process `name` (`simulator-2` is a `simulator`) runs on this host.
    fn runs_here(&self, name: &str) -> bool {
        match &self.host {
            None => true,
            Some(h) => self.hosts[h]
                .processes
                .iter()
                .any(|p| p == process_kind(name)),
        }
    }

    /// Parses and validates every process table (with the run-level keys filled in) as
    /// the process itself will, so a misspelt key, a wrong type or a value out of range
    /// fails before a run directory exists or a process starts.
    pub fn check_process_tables(&self) -> Result<()> {
        let origin = &self.origin;
        for (name, table) in self.process_tables() {
            let text = toml::to_string(&table).with_context(|| format!("{origin}: [{name}]"))?;
            check_process_config(process_kind(&name), &text, &format!("[{name}]"))
                .with_context(|| format!("{origin}: in [{name}]"))?;
        }
        Ok(())
    }

    /// The config table of each process to start, in start order, with the run-level
    /// keys filled in.
    /// `simulators = K` gives K simulator tables (see [`RunSettings::simulators`]); with
    /// more than one, the learner coalesces waiting samples (`train_every_sample =
    /// false`) unless its table says otherwise.
    pub fn process_tables(&self) -> Vec<(String, toml::Table)> {
        let run = &self.run;
        let k = run.simulators.max(1);
        run.processes
            .iter()
            .flat_map(|p| {
                let sources = if p == "simulator" { 1..=k } else { 1..=1 };
                sources.map(move |s| (p, s))
            })
            .map(|(p, s)| {
                let mut t = self.raw.get(p).cloned().unwrap_or_default();
                let (seed, episodes) = if p == "simulator" {
                    let share =
                        run.episodes / k as u64 + u64::from(s <= (run.episodes % k as u64) as u32);
                    (
                        run.seed
                            .wrapping_add((s as u64 - 1) * SIMULATOR_SEED_STRIDE),
                        share,
                    )
                } else {
                    (run.seed, run.episodes)
                };
                if p == "learner" && k > 1 && !t.contains_key("train_every_sample") {
                    t.insert("train_every_sample".into(), toml::Value::Boolean(false));
                }
                if p == "learner"
                    && let Some(h) = &run.evaluate
                    && h.every > 0
                {
                    t.insert(
                        "snapshot_every".into(),
                        toml::Value::Integer(h.every as i64),
                    );
                }
                for key in owned_keys(p) {
                    let v = match *key {
                        "seed" => toml::Value::Integer(seed as i64),
                        "episodes" => toml::Value::Integer(episodes as i64),
                        "feature_set" => toml::Value::String(run.feature_set.name().to_string()),
                        "model" => toml::Value::String(run.model.name().to_string()),
                        "target" => toml::Value::Float(run.target),
                        "target_changes" => target_changes_value(&run.target_changes),
                        "reward" => serialized(&run.reward),
                        "reward_changes" => serialized(&run.reward_changes),
                        "lock_step" => toml::Value::Boolean(run.lock_step),
                        "bounds" => bounds_table(&run.bounds),
                        "strategies" => serialized(&run.strategies),
                        _ => continue,
                    };
                    t.insert((*key).to_string(), v);
                }
                let name = if p == "simulator" {
                    simulator_name(s)
                } else {
                    p.clone()
                };
                (name, t)
            })
            .filter(|(name, _)| self.runs_here(name))
            .chain(self.tunnel_table())
            .collect()
    }

    /// The tunnel's table on a host of a multi-host run.
    fn tunnel_table(&self) -> Option<(String, toml::Table)> {
        let host = self.host.as_deref()?;
        let config = crate::hosts::tunnel_config(
            &self.hosts,
            host,
            &self.network_run_key(),
            self.run.spec().stages.len(),
        );
        let table = toml::Table::try_from(&config).ok()?;
        Some(("tunnel".to_string(), table))
    }

    /// Reads and parses the file at `path`; relative paths in its process tables become
    /// relative to its directory.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading launch file {}", path.display()))?;
        let mut file = Self::parse(&text, &path.display().to_string())?;
        let dir = path.parent().unwrap_or(Path::new("."));
        for (process, table) in &mut file.raw {
            absolutize_paths(process, table, dir).with_context(|| format!("{}", path.display()))?;
        }
        Ok(file)
    }

    /// The episode sources (the simulators, or the bridge), by process name.
    /// On a host of a multi-host run, those of this host (none on the other hosts).
    pub fn episode_sources(&self) -> Vec<String> {
        let all = match self.run.processes.iter().find(|p| *p == "bridge") {
            Some(b) => vec![b.clone()],
            None => (1..=self.run.simulators.max(1))
                .map(simulator_name)
                .collect(),
        };
        all.into_iter().filter(|n| self.runs_here(n)).collect()
    }
}

/// A name that is safe as one path component: non-empty, letters, digits, '-', '_' or
/// '.' only (so it can never reach outside the directory it is joined to with a suffix).
pub(crate) fn is_plain_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_run_keys_flow_into_process_tables() -> Result<()> {
        let f = LaunchFile::parse(
            "[run]\nseed = 7\nepisodes = 3\n[simulator]\nparticles = 100\n",
            "t",
        )?;
        assert_eq!(f.run.episodes, 3);
        let tables = f.process_tables();
        let sim = &tables
            .iter()
            .find(|(n, _)| n == "simulator")
            .expect("sim")
            .1;
        assert_eq!(sim["particles"].as_integer(), Some(100));
        assert_eq!(sim["seed"].as_integer(), Some(7));
        assert_eq!(sim["episodes"].as_integer(), Some(3));
        let learner = &tables
            .iter()
            .find(|(n, _)| n == "learner")
            .expect("learner")
            .1;
        assert_eq!(learner["model"].as_str(), Some("nn"));
        assert!(!learner.contains_key("bounds"));
        // The task's strategies reach every process that needs them, and each reads them.
        let both = LaunchFile::parse("[run]\nstrategies = [\"tip\", \"shake\"]\n", "t")?;
        for (name, table) in both.process_tables() {
            let strategies = table["strategies"].as_array().map(|a| a.len());
            assert_eq!(strategies, Some(2), "{name}");
            check_process_config(&name, &toml::to_string(&table)?, &name)?;
        }
        let planner = &tables
            .iter()
            .find(|(n, _)| n == "planner")
            .expect("planner")
            .1;
        let pour_x = planner["bounds"]["pour_x"].as_array().expect("pour_x");
        assert_eq!(pour_x[0].as_float(), Some(-0.15));
        assert_eq!(sim["bounds"]["grasp"].as_array().map(|a| a.len()), Some(2));
        assert!(!learner.contains_key("episodes"));
        Ok(())
    }

    #[test]
    fn several_simulators_get_their_own_name_seed_source_and_share_of_episodes() -> Result<()> {
        let f = LaunchFile::parse(
            "[run]\nseed = 7\nepisodes = 10\nsimulators = 3\nlock_step = false\n",
            "t",
        )?;
        f.validate()?;
        f.check_process_tables()?;
        let tables = f.process_tables();
        let names: Vec<&str> = tables.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "learner",
                "planner",
                "simulator",
                "simulator-2",
                "simulator-3"
            ]
        );
        let sims: Vec<(i64, i64)> = tables[2..]
            .iter()
            .map(|(_, t)| {
                (
                    t["seed"].as_integer().unwrap_or(-1),
                    t["episodes"].as_integer().unwrap_or(-1),
                )
            })
            .collect();
        assert_eq!(sims, [(7, 4), (1_000_007, 3), (2_000_007, 3)]);
        assert_eq!(tables[0].1["train_every_sample"].as_bool(), Some(false));
        assert_eq!(
            f.episode_sources(),
            ["simulator", "simulator-2", "simulator-3"]
        );
        assert_eq!(
            names
                .iter()
                .map(|n| (process_kind(n), source_id(n)))
                .collect::<Vec<_>>(),
            [
                ("learner", 1),
                ("planner", 1),
                ("simulator", 1),
                ("simulator", 2),
                ("simulator", 3)
            ]
        );
        // One simulator: the tables as before (no learner key added).
        let one = LaunchFile::parse("[run]\nseed = 7\n", "t")?.process_tables();
        assert!(!one[0].1.contains_key("train_every_sample"));
        assert_eq!(one[2].0, "simulator");
        // The learner's own choice stands.
        let own = LaunchFile::parse(
            "[run]\nsimulators = 2\nlock_step = false\n[learner]\ntrain_every_sample = true\n",
            "t",
        )?
        .process_tables();
        assert_eq!(own[0].1["train_every_sample"].as_bool(), Some(true));
        for (text, needle) in [
            ("[run]\nsimulators = 2\n", "needs lock_step = false"),
            ("[run]\nsimulators = 0\n", "simulators must be 1 to 8"),
            (
                "[run]\nsimulators = 9\nlock_step = false\n",
                "simulators must be 1 to 8",
            ),
            (
                "[run]\nsimulators = 4\nlock_step = false\nepisodes = 3\n",
                "at least simulators",
            ),
            (
                "[run]\nsimulators = 2\nlock_step = false\nprocesses = [\"learner\", \"planner\", \"bridge\"]\n",
                "needs the simulator",
            ),
            ("[run]\nstrategies = []\n", "strategies is empty"),
        ] {
            let err = LaunchFile::parse(text, "f.toml").and_then(|f| f.validate());
            let err = format!("{:#}", err.expect_err(text));
            assert!(err.contains(needle), "{text:?} gave {err}");
        }
        Ok(())
    }

    #[test]
    fn errors_name_what_is_wrong() {
        let cases = [
            ("[run]\nsed = 1\n", "sed"),
            ("[run]\nmodel = \"gp\"\n", "model"),
            ("[run]\nfeature_set = \"tiny\"\n", "feature_set"),
            ("[simulatr]\n", "simulatr"),
            ("[simulator]\nseed = 3\n", "set seed in [run]"),
            ("[run]\nprocesses = [\"learner\"]\n", "exactly one"),
            ("[run]\ntarget = 1.5\n", "target"),
            (
                "[run]\nbounds = { pour_x = [0.1, -0.1] }\n",
                "bounds.pour_x",
            ),
            (
                "[planner]\nbounds = { pour_x = [-0.1, 0.1] }\n",
                "set bounds in [run]",
            ),
            ("not toml [", "not valid TOML"),
            // A run name cannot lead the run directory out of runs_dir.
            ("[run]\nname = \"../../etc\"\n", "[run] name"),
            ("[run]\nname = \"/tmp/x\"\n", "[run] name"),
            ("[run]\nname = \"\"\n", "[run] name"),
        ];
        for (text, needle) in cases {
            let err = format!("{:#}", LaunchFile::parse(text, "f.toml").expect_err(text));
            assert!(err.contains(needle), "{text:?} gave {err}");
        }
    }

    #[test]
    fn relative_paths_in_process_tables_are_relative_to_the_launch_file() -> Result<()> {
        let dir = std::env::temp_dir().join(format!("tl-launch-paths-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let file = dir.join("reuse.toml");
        std::fs::write(
            &file,
            "[learner]\nprior = { log = \"data/old.log\", stages = [3] }\n",
        )?;
        let f = LaunchFile::load(&file)?;
        let got = f.raw["learner"]["prior"]["log"].as_str().map(PathBuf::from);
        std::fs::remove_dir_all(&dir)?;
        assert_eq!(got, Some(std::path::absolute(dir.join("data/old.log"))?));
        let mut t: toml::Table = toml::from_str("prior = { log = \"/abs/x.log\" }")?;
        absolutize_paths("learner", &mut t, Path::new("/elsewhere"))?;
        assert_eq!(t["prior"]["log"].as_str(), Some("/abs/x.log"));
        let mut other: toml::Table = toml::from_str("prior = { log = \"x.log\" }")?;
        absolutize_paths("planner", &mut other, Path::new("/elsewhere"))?;
        assert_eq!(
            other["prior"]["log"].as_str(),
            Some("x.log"),
            "no path key there"
        );
        Ok(())
    }
}
