//! `launcher compare-planners RUN_DIR`: the plan methods (stochastic DDP, grid search,
//! random search, CEM) compared over the same learned models, the checkpoints of one
//! run. Each method gets its own [`PlannerCore`] holding those models and no past
//! episode, with exploration and the "keep the best past episode" rule switched off, so
//! only the optimiser differs. Every method then runs the same simulated episodes (the
//! seeds a run with seed `first_seed` would use), asked at each decision stage exactly
//! as the bus sender asks (stage 1 is planned again from the observed x1). Recorded per
//! method and episode: the plan's predicted J, the time of each plan, and the simulated
//! return, poured and spilled amounts.

use anyhow::{Context, Result, bail};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tasklevel_episode::EpisodeTask;
use tasklevel_learner::LearnerConfig;
use tasklevel_msgs::{
    FixedVec, Header, MAX_STAGES, PLAN_RESP_INVALID_REQUEST, PlanRequest, PlanResponse, StateVec,
};
use tasklevel_planner::config::{PlanMethod, PlannerConfig};
use tasklevel_planner::planning::PlannerCore;
use tasklevel_process::ProcessConfig;
use tasklevel_simulator::node::request_seed;
use tasklevel_simulator::{
    ActionSource, BoxError, EpisodeOptions, EpisodeSummary, SimConfig, Transition, TransitionSink,
    run_episode_with,
};
use tasklevel_task::{Strategy, SubProcess};

/// Flags of `launcher compare-planners`.
#[derive(Debug, Clone, clap::Args)]
pub struct CompareArgs {
    /// Run directory with `models/stage-<n>.model` and the simulator.toml, planner.toml
    /// and learner.toml the run used (only read).
    pub run_dir: PathBuf,
    /// Episodes each method runs.
    #[arg(long, default_value_t = 10)]
    pub episodes: u64,
    /// Seed of the comparison's episode 0; episode k has simulator seed S + k, as a run
    /// with seed S has (default: the run's seed + its episodes, the first seed it did
    /// not learn from).
    #[arg(long)]
    pub first_seed: Option<u64>,
    /// Plan methods, comma-separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "ddp,grid,random,cem"
    )]
    pub methods: Vec<PlanMethod>,
    /// Plans grid, random and cem evaluate per request (default: planner.toml's
    /// `search_budget`); DDP's effort is its own config's.
    #[arg(long)]
    pub search_budget: Option<usize>,
    /// CSV of every (method, episode) row (default:
    /// `compare-planners-<run dir name>.csv` in the current directory).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// No progress lines, only warnings and errors in the log.
    #[arg(short, long)]
    pub quiet: bool,
}

/// What the comparison does, beyond the run directory.
#[derive(Debug, Clone)]
pub struct CompareOptions {
    /// Episodes each method runs.
    pub episodes: u64,
    /// Seed of episode 0 (`None`: the run's seed + its episodes).
    pub first_seed: Option<u64>,
    /// Methods, in table order.
    pub methods: Vec<PlanMethod>,
    /// Overrides `search_budget` of planner.toml.
    pub search_budget: Option<usize>,
    /// Progress lines on stderr.
    pub progress: bool,
}

/// The configs and checkpoints of a run directory.
#[derive(Debug, Clone)]
pub struct RunFiles {
    /// The run directory.
    pub run_dir: PathBuf,
    /// simulator.toml.
    pub sim: SimConfig,
    /// planner.toml.
    pub planner: PlannerConfig,
    /// learner.toml.
    pub learner: LearnerConfig,
    /// Per stage: the checkpoint file and its bytes.
    pub models: Vec<(usize, PathBuf, Vec<u8>)>,
}

/// Reads the configs and the checkpoints of `run_dir`; a missing or unusable file is
/// an error naming it.
pub fn load_run(run_dir: &Path) -> Result<RunFiles> {
    load_run_with_models(run_dir, &run_dir.join("models"))
}

/// [`load_run`] with the checkpoints of `models_dir` (a snapshot of the run's models).
pub fn load_run_with_models(run_dir: &Path, models_dir: &Path) -> Result<RunFiles> {
    if !run_dir.is_dir() {
        bail!("run directory {} does not exist", run_dir.display());
    }
    let file = |name: &str| -> Result<PathBuf> {
        let p = run_dir.join(name);
        if !p.is_file() {
            bail!(
                "{} is missing: a run directory written by the launcher has simulator.toml, \
                 planner.toml, learner.toml and models/stage-<n>.model",
                p.display()
            );
        }
        Ok(p)
    };
    let sim_path = file("simulator.toml")?;
    let planner_path = file("planner.toml")?;
    let learner_path = file("learner.toml")?;
    let sim = SimConfig::load(&sim_path)?;
    let planner = PlannerConfig::load(&planner_path)?;
    let learner = LearnerConfig::load(&learner_path)?;
    let set = sim.feature_set;
    if planner.feature_set != set || learner.feature_set != set {
        bail!(
            "{}: the feature sets differ (simulator {}, planner {}, learner {})",
            run_dir.display(),
            set.name(),
            planner.feature_set.name(),
            learner.feature_set.name()
        );
    }
    if planner.bounds != sim.bounds {
        tracing::warn!(
            "the planner's action bounds differ from the simulator's; the simulator clamps"
        );
    }
    // The models of every branch of the run's task (a shaking-only run has no tipping
    // model).
    let spec = learner.spec();
    let mut used: Vec<usize> = spec
        .strategies
        .iter()
        .filter_map(|&s| spec.branch(s))
        .flatten()
        .collect();
    used.sort_unstable();
    used.dedup();
    let mut models = Vec::with_capacity(used.len());
    for n in used {
        let path = models_dir.join(format!("stage-{n}.model"));
        if !path.is_file() {
            bail!(
                "{} is missing: no checkpoint of stage {n} (the learner writes \
                 models/stage-<n>.model into the run directory)",
                path.display()
            );
        }
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        models.push((n, path, bytes));
    }
    Ok(RunFiles {
        run_dir: run_dir.to_path_buf(),
        sim,
        planner,
        learner,
        models,
    })
}

impl RunFiles {
    /// Hands every checkpoint to `core`; one that does not fit its task, or holds no
    /// sample, is an error naming the file.
    pub fn give_models(&self, core: &mut PlannerCore) -> Result<()> {
        for (n, path, bytes) in &self.models {
            let taken = core
                .accept_checkpoint(*n, bytes)
                .with_context(|| format!("{}", path.display()))?;
            if !taken {
                bail!("{}: the checkpoint holds no sample", path.display());
            }
        }
        Ok(())
    }
}

/// The planner config of `method`: the run's, with exploration and the incumbent rule
/// off and no past-episode starts, so the plan comes from the optimiser alone.
pub fn method_config(
    base: &PlannerConfig,
    method: PlanMethod,
    search_budget: Option<usize>,
) -> PlannerConfig {
    PlannerConfig {
        method,
        search_budget: search_budget.unwrap_or(base.search_budget),
        explore_until_poured: None,
        keep_best_within_sd: None,
        past_starts: 0,
        lock_step: false,
        ..base.clone()
    }
}

/// A planner core of `method` holding the run's models; an error unless every stage
/// is predictable (the planner would explore instead of plan).
pub fn method_core(
    files: &RunFiles,
    method: PlanMethod,
    search_budget: Option<usize>,
) -> Result<PlannerCore> {
    let mut core = PlannerCore::new(method_config(&files.planner, method, search_budget))?;
    files.give_models(&mut core)?;
    if !core.predictable_from(0) {
        let samples: Vec<u64> = (0..core.spec.stages.len())
            .map(|n| core.version(n))
            .collect();
        bail!(
            "the checkpoints of {} do not make every stage predictable (samples per stage \
             {samples:?}, min_samples {}, or a model is untrained): the planner would explore \
             instead of plan",
            files.run_dir.display(),
            core.config.min_samples
        );
    }
    Ok(core)
}

/// One answered plan request.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// Decision stage (sub-process) the request was for.
    pub stage: usize,
    /// The observed state it was made in.
    pub state: Vec<f64>,
    /// The action of `stage` executed.
    pub action: Vec<f64>,
    /// The whole response.
    pub response: PlanResponse,
    /// The plan's objective `J = E[return] + κ·spread` (planner.toml's κ).
    pub predicted_j: f64,
    /// The answer was exploratory (a planning failure fell back on random actions).
    pub exploratory: bool,
    /// Wall time of `PlannerCore::answer`.
    pub plan_time: Duration,
}

/// One episode of one method.
#[derive(Debug, Clone)]
pub struct CompareRow {
    /// The method that planned it.
    pub method: PlanMethod,
    /// Episode index k of the comparison.
    pub episode: u64,
    /// Its simulator seed (first seed + k).
    pub seed: u64,
    /// The plan requests of its decision stages, in order.
    pub decisions: Vec<Decision>,
    /// What the simulator made of it.
    pub summary: EpisodeSummary,
}

impl CompareRow {
    /// The predicted J of the plan made at stage 0.
    pub fn predicted_j(&self) -> f64 {
        self.decisions.first().map_or(f64::NAN, |d| d.predicted_j)
    }

    /// |poured − target|.
    pub fn abs_error(&self) -> f64 {
        (self.summary.record.poured - self.summary.record.target).abs()
    }

    /// Whether any of its answers was exploratory.
    pub fn exploratory(&self) -> bool {
        self.decisions.iter().any(|d| d.exploratory)
    }
}

/// The result of a comparison.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// The run directory the models came from.
    pub run_dir: PathBuf,
    /// Seed of episode 0.
    pub first_seed: u64,
    /// Decision stages and their action names (CSV columns).
    pub decision_stages: Vec<(usize, Vec<String>)>,
    /// Every (episode, method) row, episode by episode, methods in the given order.
    pub rows: Vec<CompareRow>,
}

/// Asks a planner core at each decision stage, as the bus sender would.
#[derive(Debug)]
pub(crate) struct PlannerSource<'a> {
    pub(crate) core: &'a PlannerCore,
    /// Seed mixed into the request seeds (the run seed of a run).
    pub(crate) run_seed: u64,
    /// The episode's reward (from [`ActionSource::begin`]) and x0 (its first request's).
    pub(crate) task: EpisodeTask,
    pub(crate) decisions: Vec<Decision>,
    /// The strategies the plans may choose among (default: all of the core's task).
    pub(crate) strategies: Vec<Strategy>,
    /// The flow-control actions of the plan made after the move.
    flow_actions: Vec<f64>,
}

impl<'a> PlannerSource<'a> {
    /// A source asking `core`, with request seeds mixed from `run_seed`.
    pub(crate) fn new(core: &'a PlannerCore, run_seed: u64) -> Self {
        Self {
            core,
            run_seed,
            task: EpisodeTask::default(),
            decisions: Vec::new(),
            strategies: core.spec.strategies.clone(),
            flow_actions: Vec::new(),
        }
    }

    fn request(&self, episode: u64, stage: usize, state: &[f64]) -> Result<PlanRequest> {
        // What `BusEpisodeIo` sends, minus lock-step (flag and sample counts only decide
        // when the planner answers, not what).
        Ok(PlanRequest {
            header: Header::new(1, 0, episode, stage as u32, 0.0),
            state: StateVec::from_slice(state).context("state longer than a message allows")?,
            num_stages: tasklevel_task::NUM_SUBPROCESSES as u32,
            flags: 0,
            samples_sent: [0; MAX_STAGES],
            reward_params: FixedVec::from_slice(&self.task.reward.params())
                .context("reward params")?,
            deadline_ms: u32::MAX,
            seed: request_seed(self.run_seed, episode, stage),
            initial_state: StateVec::from_slice(&self.task.initial_state)
                .context("x0 longer than a message allows")?,
            strategies: Strategy::mask(&self.task.strategies),
            ..Default::default()
        })
    }

    /// The plan's strategy and action for decision stage `stage` (at stage 2: the
    /// strategy's flow-control actions, none for tipping).
    fn plan(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<(Strategy, Vec<f64>)> {
        if stage == 0 {
            // The grasp starts from x0.
            self.task.initial_state = state.to_vec();
        }
        let req = self.request(episode, stage, state)?;
        let start = Instant::now();
        let resp = self.core.answer(&req, false);
        let plan_time = start.elapsed();
        if resp.flags & PLAN_RESP_INVALID_REQUEST != 0 {
            bail!("the planner refused the request of episode {episode} stage {stage}");
        }
        let (strategy, action) =
            tasklevel_episode::planned_action(&resp, stage, &self.task.strategies)
                .with_context(|| format!("the plan for episode {episode} stage {stage}"))?;
        let exploratory = resp.exploratory_stages != 0;
        if exploratory && self.core.config.method != PlanMethod::Nearest {
            tracing::warn!(
                method = self.core.config.method.name(),
                episode,
                stage,
                "the answer is exploratory (planning failed?)"
            );
        }
        self.decisions.push(Decision {
            stage,
            state: state.to_vec(),
            action: action.clone(),
            predicted_j: resp.expected_return + self.core.config.kappa * resp.return_std,
            exploratory,
            plan_time,
            response: resp,
        });
        Ok((strategy, action))
    }
}

impl ActionSource for PlannerSource<'_> {
    fn begin(&mut self, _episode: u64, reward: &tasklevel_task::Reward) -> Result<(), BoxError> {
        self.task = EpisodeTask {
            reward: *reward,
            initial_state: Vec::new(),
            strategies: self.strategies.clone(),
        };
        Ok(())
    }

    fn actions(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<Vec<f64>, BoxError> {
        if stage == SubProcess::Shake.index() {
            // Planned with the strategy after the move.
            return Ok(std::mem::take(&mut self.flow_actions));
        }
        Ok(self.plan(episode, stage, state)?.1)
    }

    fn strategy(&mut self, episode: u64, x2: &[f64]) -> Result<Strategy, BoxError> {
        if self.strategies == [Strategy::Tip] {
            return Ok(Strategy::Tip);
        }
        let (strategy, action) = self.plan(episode, 2, x2)?;
        self.flow_actions = action;
        Ok(strategy)
    }
}

/// Drops what the episode produces (nothing learns during a comparison).
#[derive(Debug)]
pub(crate) struct Discard;

impl TransitionSink for Discard {
    fn transition(&mut self, _t: &Transition) -> Result<(), BoxError> {
        Ok(())
    }
    fn episode_end(&mut self, _s: &EpisodeSummary) -> Result<(), BoxError> {
        Ok(())
    }
}

/// The simulator config and seed of the comparison's episode `k`: what a run with seed
/// `first_seed` uses for its episode k.
pub fn episode_config(sim: &SimConfig, first_seed: u64, k: u64) -> (SimConfig, u64) {
    let run = SimConfig {
        seed: first_seed,
        ..sim.clone()
    };
    (run.for_episode(k), run.episode_seed(k))
}

/// Runs the comparison on the checkpoints of `run_dir`.
pub fn compare(run_dir: &Path, opts: &CompareOptions) -> Result<Comparison> {
    if opts.methods.is_empty() {
        bail!("no plan method to compare");
    }
    let files = load_run(run_dir)?;
    let first_seed = opts
        .first_seed
        .unwrap_or_else(|| files.sim.episode_seed(files.sim.episodes));
    let cores: Vec<PlannerCore> = opts
        .methods
        .iter()
        .map(|&m| method_core(&files, m, opts.search_budget))
        .collect::<Result<_>>()?;
    let spec = &cores[0].spec;
    let decision_stages = spec
        .decision_stages()
        .into_iter()
        .map(|n| (n, spec.stages[n].action_names.clone()))
        .collect();
    if opts.progress {
        eprintln!(
            "comparing {} on the models of {} ({}; samples per stage {:?}), {} episodes from \
             seed {first_seed}, {} spheres",
            opts.methods
                .iter()
                .map(|&m| m.name())
                .collect::<Vec<_>>()
                .join(", "),
            run_dir.display(),
            files.learner.describe_model(),
            (0..spec.stages.len())
                .map(|n| cores[0].version(n))
                .collect::<Vec<_>>(),
            opts.episodes,
            files.sim.particles
        );
    }
    let mut rows = Vec::new();
    for k in 0..opts.episodes {
        let (cfg, seed) = episode_config(&files.sim, first_seed, k);
        for core in &cores {
            let method = core.config.method;
            let mut source = PlannerSource::new(core, first_seed);
            let opts_k = EpisodeOptions {
                index: k,
                record_dir: None,
            };
            let summary = run_episode_with(&cfg, seed, &opts_k, &mut source, &mut Discard)
                .with_context(|| format!("episode {k} (seed {seed}) with {}", method.name()))?;
            let row = CompareRow {
                method,
                episode: k,
                seed,
                decisions: source.decisions,
                summary,
            };
            if opts.progress {
                let ms: Vec<String> = row
                    .decisions
                    .iter()
                    .map(|d| format!("{:.0}", d.plan_time.as_secs_f64() * 1e3))
                    .collect();
                eprintln!(
                    "[{}/{}] {:<6} seed {seed}: return {:.3} (J {:.3}), poured {:.3}, spilled \
                     {:.3}, plans {} ms{}",
                    k + 1,
                    opts.episodes,
                    method.name(),
                    row.summary.record.ret,
                    row.predicted_j(),
                    row.summary.record.poured,
                    row.summary.record.spilled,
                    ms.join(" + "),
                    if row.exploratory() {
                        " (exploratory)"
                    } else {
                        ""
                    }
                );
            }
            rows.push(row);
        }
    }
    Ok(Comparison {
        run_dir: run_dir.to_path_buf(),
        first_seed,
        decision_stages,
        rows,
    })
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { f64::NAN } else { s / n as f64 }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

impl Comparison {
    /// The methods in the order of the rows.
    pub fn methods(&self) -> Vec<PlanMethod> {
        let mut out: Vec<PlanMethod> = Vec::new();
        for r in &self.rows {
            if !out.contains(&r.method) {
                out.push(r.method);
            }
        }
        out
    }

    /// The per-method table: mean |poured − target|, mean spill, mean simulated return,
    /// mean predicted J (stage 0), median wall time per plan.
    pub fn table(&self) -> String {
        let mut t = format!(
            "{:<7} {:>4} {:>5} {:>16} {:>10} {:>11} {:>12} {:>14}\n",
            "method",
            "n",
            "expl",
            "|poured-target|",
            "spill",
            "return",
            "predicted J",
            "plan ms (med)"
        );
        for m in self.methods() {
            let rows: Vec<&CompareRow> = self.rows.iter().filter(|r| r.method == m).collect();
            let times: Vec<f64> = rows
                .iter()
                .flat_map(|r| &r.decisions)
                .map(|d| d.plan_time.as_secs_f64() * 1e3)
                .collect();
            let _ = writeln!(
                t,
                "{:<7} {:>4} {:>5} {:>16.4} {:>10.4} {:>11.4} {:>12.4} {:>14.1}",
                m.name(),
                rows.len(),
                rows.iter().filter(|r| r.exploratory()).count(),
                mean(rows.iter().map(|r| r.abs_error())),
                mean(rows.iter().map(|r| r.summary.record.spilled)),
                mean(rows.iter().map(|r| r.summary.record.ret)),
                mean(rows.iter().map(|r| r.predicted_j())),
                median(times),
            );
        }
        t
    }

    /// Every row as CSV: method, episode, seed, target, per decision stage n its actions,
    /// predicted J, predicted return and spread, wall and planner time, evaluations;
    /// then exploratory, the simulated return, poured, spilled, |poured − target|, why
    /// flow control stopped.
    pub fn csv(&self) -> String {
        let mut out = String::from("method,episode,seed,target");
        for (n, names) in &self.decision_stages {
            for a in names {
                let _ = write!(out, ",{a}");
            }
            for c in [
                "predicted_j",
                "predicted_return",
                "return_sd",
                "plan_ms",
                "planner_us",
                "evaluations",
            ] {
                let _ = write!(out, ",{c}_stage{n}");
            }
        }
        out.push_str(",exploratory,return,poured,spilled,abs_error,stop_reason\n");
        for r in &self.rows {
            let s = &r.summary;
            let _ = write!(
                out,
                "{},{},{},{}",
                r.method.name(),
                r.episode,
                r.seed,
                s.record.target
            );
            for (n, names) in &self.decision_stages {
                let d = r.decisions.iter().find(|d| d.stage == *n);
                for i in 0..names.len() {
                    out.push(',');
                    if let Some(v) = d.and_then(|d| d.action.get(i)) {
                        let _ = write!(out, "{v}");
                    }
                }
                match d {
                    Some(d) => {
                        let _ = write!(
                            out,
                            ",{},{},{},{:.3},{},{}",
                            d.predicted_j,
                            d.response.expected_return,
                            d.response.return_std,
                            d.plan_time.as_secs_f64() * 1e3,
                            d.response.stats.plan_time_us,
                            d.response.stats.evaluations
                        );
                    }
                    None => out.push_str(",,,,,,"),
                }
            }
            let _ = writeln!(
                out,
                ",{},{},{},{},{},{:?}",
                u8::from(r.exploratory()),
                s.record.ret,
                s.record.poured,
                s.record.spilled,
                r.abs_error(),
                s.stop_reason
            );
        }
        out
    }
}

/// `launcher compare-planners`: runs the comparison, prints the table, writes the CSV.
pub fn run_compare(args: &CompareArgs) -> Result<Comparison> {
    let opts = CompareOptions {
        episodes: args.episodes,
        first_seed: args.first_seed,
        methods: args.methods.clone(),
        search_budget: args.search_budget,
        progress: !args.quiet,
    };
    let out = match &args.out {
        Some(p) => p.clone(),
        None => {
            let name = args
                .run_dir
                .canonicalize()
                .ok()
                .and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
                .unwrap_or_else(|| "run".into());
            PathBuf::from(format!("compare-planners-{name}.csv"))
        }
    };
    let c = compare(&args.run_dir, &opts)?;
    std::fs::write(&out, c.csv()).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "models of {}, {} episodes per method from seed {}",
        c.run_dir.display(),
        args.episodes,
        c.first_seed
    );
    print!("{}", c.table());
    println!("rows: {}", out.display());
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_parse_by_name_and_unknown_ones_are_named() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: CompareArgs,
        }
        use clap::Parser;
        let cli = Cli::try_parse_from(["x", "run", "--methods", "cem,ddp"]).expect("parses");
        assert_eq!(cli.args.methods, [PlanMethod::Cem, PlanMethod::Ddp]);
        let all = Cli::try_parse_from(["x", "run"]).expect("parses");
        assert_eq!(all.args.methods, PlanMethod::ALL[..4]);
        let e = Cli::try_parse_from(["x", "run", "--methods", "ddp,annealing"])
            .err()
            .expect("unknown method");
        assert!(e.to_string().contains("annealing"), "{e}");
    }

    #[test]
    fn a_method_config_plans_with_the_optimiser_alone() {
        let base = PlannerConfig {
            explore_until_poured: Some(0.5),
            keep_best_within_sd: Some(1.0),
            ..PlannerConfig::default()
        };
        let c = method_config(&base, PlanMethod::Cem, Some(640));
        assert_eq!((c.method, c.search_budget), (PlanMethod::Cem, 640));
        assert_eq!(
            (c.explore_until_poured, c.keep_best_within_sd),
            (None, None)
        );
        assert_eq!(c.past_starts, 0);
        assert_eq!(
            method_config(&base, PlanMethod::Grid, None).search_budget,
            10_000
        );
    }

    #[test]
    fn medians_of_odd_and_even_counts() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(vec![]).is_nan());
    }
}
