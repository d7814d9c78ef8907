//! `launcher evaluate RUN_DIR`: a run's planner and models on contexts it never saw.
//! Context k is the one `simulator --standalone --config RUN_DIR/simulator.toml --seed
//! S+k --episodes 1` draws (episode 0 of a run with seed S+k), so any other method can be
//! replayed on the same contexts. The run's planner plans with its final models (or a
//! snapshot's, `--after-episodes N`) with no exploration rule, no past episode replayed
//! and none as a starting point; only the nearest-context baseline, which is nothing
//! but replay, reads the run's past episodes (those before N). Nothing is learned and
//! the run directory is only read.

use crate::compare::{Decision, Discard, PlannerSource, RunFiles, load_run_with_models};
use anyhow::{Context, Result, bail};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use tasklevel_learner::stage::snapshot_dir_name;
use tasklevel_planner::config::{PlanMethod, PlannerConfig};
use tasklevel_planner::memory::EpisodeMemory;
use tasklevel_planner::planning::PlannerCore;
use tasklevel_simulator::{EpisodeOptions, EpisodeSummary, SimConfig, run_episode_with};
use tasklevel_task::Strategy;

/// Default first seed of the held-out contexts: far from the seeds a run's episodes use
/// (its seed + episode index).
pub const HELD_OUT_SEED: u64 = 1_000_000;

/// Flags of `launcher evaluate`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvaluateArgs {
    /// Run directory (its simulator.toml, planner.toml, learner.toml, models/ and
    /// planner-episodes.jsonl; only read).
    pub run_dir: PathBuf,
    /// Held-out contexts.
    #[arg(long, default_value_t = 20)]
    pub contexts: u64,
    /// Seed S of context 0: context k is the one a standalone simulator with seed S+k
    /// draws for its episode 0.
    #[arg(long, default_value_t = HELD_OUT_SEED)]
    pub seed: u64,
    /// Plan with the models the run had after N episodes
    /// (`models/after-episode-<N>/`, written by the learner's `snapshot_every`), and for
    /// the nearest-context baseline with the episodes before N (default: the final
    /// models and every episode).
    #[arg(long, value_name = "N")]
    pub after_episodes: Option<u64>,
    /// CSV of every context (default: `evaluate-<run dir name>.csv` in the current
    /// directory).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Contexts simulated at a time (the results do not depend on it).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Plan with only these of the run's flow-control strategies, comma-separated
    /// (`tip`, `shake`; default: all of the run's), e.g. to hold the planner's choice
    /// against always one strategy on the same models.
    #[arg(long, value_delimiter = ',', value_parser = parse_strategy)]
    pub strategies: Option<Vec<Strategy>>,
    /// Compare the strategies' branches corrected by how their models' predictions
    /// missed on the run's planned episodes (the planner's `branch_calibration`), even
    /// if the run did not.
    #[arg(long)]
    pub branch_calibration: bool,
    /// No progress lines, only warnings and errors in the log.
    #[arg(short, long)]
    pub quiet: bool,
}

fn parse_strategy(s: &str) -> Result<Strategy, String> {
    Strategy::from_name(s).ok_or_else(|| format!("{s:?} is no strategy (tip, shake)"))
}

/// One held-out context and what the run's planner made of it.
#[derive(Debug, Clone)]
pub struct HeldOut {
    /// Index k of the context.
    pub context: u64,
    /// Its seed (S + k).
    pub seed: u64,
    /// The plan requests of its decision stages, in order.
    pub decisions: Vec<Decision>,
    /// The simulated episode (its context in `raw[0].context`).
    pub summary: EpisodeSummary,
}

impl HeldOut {
    /// |poured − target|.
    pub fn abs_error(&self) -> f64 {
        (self.summary.record.poured - self.summary.record.target).abs()
    }

    /// The predicted J of the plan made at stage 0.
    pub fn predicted_j(&self) -> f64 {
        self.decisions.first().map_or(f64::NAN, |d| d.predicted_j)
    }

    /// Whether any of its answers was exploratory.
    pub fn exploratory(&self) -> bool {
        self.decisions.iter().any(|d| d.exploratory)
    }
}

/// What an evaluation measured.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The run directory.
    pub run_dir: PathBuf,
    /// The planner's method.
    pub method: PlanMethod,
    /// Seed of context 0.
    pub first_seed: u64,
    /// The snapshot evaluated (`None`: the final models).
    pub after_episodes: Option<u64>,
    /// The strategies the plans chose among.
    pub strategies: Vec<Strategy>,
    /// Every context, in order.
    pub rows: Vec<HeldOut>,
}

/// The means of an evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldOutSummary {
    /// Contexts.
    pub contexts: usize,
    /// Mean |poured − target|.
    pub mean_error: f64,
    /// Mean spilled fraction.
    pub mean_spill: f64,
    /// Largest |poured − target|.
    pub max_error: f64,
    /// Contexts with |poured − target| above 0.15.
    pub above_015: usize,
    /// Mean return.
    pub mean_return: f64,
    /// Pearson correlation of the predicted J with the return (NaN with fewer than 3
    /// planned contexts or no spread).
    pub prediction_correlation: f64,
    /// Contexts with an exploratory answer.
    pub exploratory: usize,
}

/// Pearson correlation of the pairs (NaN without spread or with fewer than 3).
pub fn correlation(pairs: &[(f64, f64)]) -> f64 {
    let pairs: Vec<(f64, f64)> = pairs
        .iter()
        .copied()
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .collect();
    let n = pairs.len() as f64;
    if pairs.len() < 3 {
        return f64::NAN;
    }
    let (ma, mb) = (
        pairs.iter().map(|p| p.0).sum::<f64>() / n,
        pairs.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (a, b) in &pairs {
        sab += (a - ma) * (b - mb);
        saa += (a - ma).powi(2);
        sbb += (b - mb).powi(2);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return f64::NAN;
    }
    sab / (saa * sbb).sqrt()
}

impl Evaluation {
    /// The means over the contexts.
    pub fn summary(&self) -> HeldOutSummary {
        let n = self.rows.len().max(1) as f64;
        let errors: Vec<f64> = self.rows.iter().map(HeldOut::abs_error).collect();
        let planned: Vec<(f64, f64)> = self
            .rows
            .iter()
            .filter(|r| !r.exploratory())
            .map(|r| (r.predicted_j(), r.summary.record.ret))
            .collect();
        HeldOutSummary {
            contexts: self.rows.len(),
            mean_error: errors.iter().sum::<f64>() / n,
            mean_spill: self
                .rows
                .iter()
                .map(|r| r.summary.record.spilled)
                .sum::<f64>()
                / n,
            max_error: errors.iter().copied().fold(0.0, f64::max),
            above_015: errors.iter().filter(|&&e| e > 0.15).count(),
            mean_return: self.rows.iter().map(|r| r.summary.record.ret).sum::<f64>() / n,
            prediction_correlation: correlation(&planned),
            exploratory: self.rows.iter().filter(|r| r.exploratory()).count(),
        }
    }

    /// Every context as CSV: its index and seed, the context, the actions, the
    /// prediction, the outcome.
    pub fn csv(&self) -> String {
        let mut out = String::from(
            "context,seed,receiver_x,receiver_y,target,receiver_mouth,receiver_height,\
             source_size,grain_radius,grain_friction,grain_restitution,fill,grasp_ratio,\
             pour_x,pour_z,strategy,shake_amplitude,shake_frequency,predicted_return,return_sd,\
             exploratory,replayed,return,poured,spilled,abs_error,stop_reason\n",
        );
        for r in &self.rows {
            let s = &r.summary;
            let raw = &s.raw[0];
            let context: Vec<String> = raw.context.values().iter().map(|v| v.to_string()).collect();
            // a0, a1, the strategy and shaking's actions (NaN when tipping).
            let action = |id: usize, dim: usize| -> Vec<String> {
                match s.record.actions.get(id) {
                    Some(a) if a.len() == dim => a.iter().map(|v| v.to_string()).collect(),
                    _ => vec![f64::NAN.to_string(); dim],
                }
            };
            let mut actions = action(0, 1);
            actions.extend(action(1, 2));
            actions.push(s.strategy.name().to_string());
            actions.extend(action(tasklevel_task::SubProcess::Shake.index(), 2));
            let first = r.decisions.first();
            let _ = writeln!(
                    out,
                    "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:?}",
                    r.context,
                    r.seed,
                    raw.receiver_center[0],
                    raw.receiver_center[1],
                    context.join(","),
                    actions.join(","),
                    first.map_or(f64::NAN, |d| d.response.expected_return),
                    first.map_or(f64::NAN, |d| d.response.return_std),
                    u8::from(r.exploratory()),
                    u8::from(first.is_some_and(|d| d.response.flags
                        & tasklevel_msgs::PLAN_RESP_REPLAYED
                        != 0)),
                    s.record.ret,
                    s.record.poured,
                    s.record.spilled,
                    r.abs_error(),
                    s.stop_reason
                );
        }
        out
    }

    /// The summary as the lines `launcher evaluate` prints.
    pub fn report(&self) -> String {
        let s = self.summary();
        let models = match self.after_episodes {
            Some(n) => format!("the models after {n} episodes"),
            None => "the final models".into(),
        };
        format!(
            "{} ({}, {}) on {} held-out contexts from seed {}, {models}:\n\
             mean |poured - target| {:.4}, mean spill {:.4}, max |poured - target| {:.4}, \
             {} above 0.15, mean return {:.4}, corr(predicted J, return) {:.3}{}\n",
            self.run_dir.display(),
            self.method.name(),
            self.strategies
                .iter()
                .map(|s| s.name())
                .collect::<Vec<_>>()
                .join(" or "),
            s.contexts,
            self.first_seed,
            s.mean_error,
            s.mean_spill,
            s.max_error,
            s.above_015,
            s.mean_return,
            s.prediction_correlation,
            if s.exploratory > 0 {
                format!(", {} exploratory", s.exploratory)
            } else {
                String::new()
            }
        )
    }
}

/// The run's planner as evaluated: its settings with the exploration rule, the
/// keep-best rule, past starts and lock-step off, holding the models; for the
/// nearest-context baseline the past episodes before `after` (all without).
fn held_out_core(
    files: &RunFiles,
    after: Option<u64>,
    branch_calibration: bool,
    threads: usize,
) -> Result<PlannerCore> {
    let base = &files.planner;
    let config = PlannerConfig {
        branch_calibration: base.branch_calibration || branch_calibration,
        explore_until_poured: None,
        keep_best_within_sd: None,
        past_starts: 0,
        lock_step: false,
        // Contexts run side by side: one thread per plan (the plans do not depend on it).
        threads: if threads > 1 { 1 } else { base.threads },
        ..base.clone()
    };
    let mut core = PlannerCore::new(config)?;
    if core.config.method == PlanMethod::Nearest || core.config.branch_calibration {
        let past = EpisodeMemory::read(&files.run_dir).with_context(|| {
            format!(
                "reading the past episodes of {} (the nearest-context baseline replays \
                 them, branch calibration compares their returns with their predictions)",
                files.run_dir.display()
            )
        })?;
        for e in past.iter().filter(|e| after.is_none_or(|n| e.episode < n)) {
            core.remember(e);
        }
    }
    if core.config.method != PlanMethod::Nearest {
        files.give_models(&mut core)?;
        if !core.predictable_from(0) {
            tracing::warn!(
                "the models of {} do not make every stage predictable: the answers are \
                 exploratory (random in bounds)",
                files.run_dir.display()
            );
        }
    }
    Ok(core)
}

/// The simulator config and seed of held-out context `k` from first seed `first`:
/// episode 0 of a run with seed `first + k`.
pub fn context_config(sim: &SimConfig, first: u64, k: u64) -> (SimConfig, u64) {
    let run = SimConfig {
        seed: first.wrapping_add(k),
        ..sim.clone()
    };
    (run.for_episode(0), run.episode_seed(0))
}

/// Runs the evaluation of `run_dir` on `contexts` contexts from seed `first_seed`, the
/// plans choosing among `strategies` (`None`: the run's), their branches calibrated by
/// the run's episodes with `branch_calibration` (or when the run's planner was).
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    run_dir: &Path,
    contexts: u64,
    first_seed: u64,
    after_episodes: Option<u64>,
    strategies: Option<&[Strategy]>,
    branch_calibration: bool,
    threads: usize,
    progress: bool,
) -> Result<Evaluation> {
    if contexts == 0 {
        bail!("--contexts must be at least 1");
    }
    let models_dir = match after_episodes {
        Some(n) => run_dir.join("models").join(snapshot_dir_name(n)),
        None => run_dir.join("models"),
    };
    if after_episodes.is_some() && !models_dir.is_dir() {
        bail!(
            "{} does not exist: the run kept no models after that many episodes (the \
             learner's snapshot_every writes them)",
            models_dir.display()
        );
    }
    let files = load_run_with_models(run_dir, &models_dir)?;
    let core = held_out_core(&files, after_episodes, branch_calibration, threads)?;
    let strategies = match strategies {
        None => core.spec.strategies.clone(),
        Some([]) => bail!("--strategies is empty"),
        Some(list) => {
            if let Some(s) = list.iter().find(|s| !core.spec.strategies.contains(s)) {
                bail!(
                    "the run has no {s} strategy (it has {:?})",
                    core.spec
                        .strategies
                        .iter()
                        .map(|s| s.name())
                        .collect::<Vec<_>>()
                );
            }
            // In the task's order, once each.
            Strategy::ALL
                .into_iter()
                .filter(|s| list.contains(s))
                .collect()
        }
    };
    let next = std::sync::atomic::AtomicU64::new(0);
    let done = std::sync::atomic::AtomicU64::new(0);
    let slots = std::sync::Mutex::new(Vec::<(u64, Result<HeldOut>)>::new());
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if k >= contexts {
                        break;
                    }
                    let row = held_out_episode(&files.sim, &core, &strategies, first_seed, k);
                    let finished = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                    if progress && let Ok(r) = &row {
                        eprintln!(
                            "[{finished}/{contexts}] context {k} (seed {}): target {:.3}, \
                             poured {:.3}, spilled {:.3}, return {:.3} (J {:.3})",
                            r.seed,
                            r.summary.record.target,
                            r.summary.record.poured,
                            r.summary.record.spilled,
                            r.summary.record.ret,
                            r.predicted_j()
                        );
                    }
                    if let Ok(mut v) = slots.lock() {
                        v.push((k, row));
                    }
                }
            });
        }
    });
    let mut rows: Vec<(u64, Result<HeldOut>)> = slots
        .into_inner()
        .map_err(|_| anyhow::anyhow!("an evaluation worker died"))?;
    rows.sort_by_key(|(k, _)| *k);
    Ok(Evaluation {
        run_dir: run_dir.to_path_buf(),
        method: core.config.method,
        first_seed,
        after_episodes,
        strategies,
        rows: rows.into_iter().map(|(_, r)| r).collect::<Result<_>>()?,
    })
}

/// Simulates held-out context `k` with `core` planning among `strategies`.
fn held_out_episode(
    sim: &SimConfig,
    core: &PlannerCore,
    strategies: &[Strategy],
    first: u64,
    k: u64,
) -> Result<HeldOut> {
    let (cfg, seed) = context_config(sim, first, k);
    let mut source = PlannerSource::new(core, seed);
    source.strategies = strategies.to_vec();
    let summary = run_episode_with(
        &cfg,
        seed,
        &EpisodeOptions::default(),
        &mut source,
        &mut Discard,
    )
    .with_context(|| format!("held-out context {k} (seed {seed})"))?;
    Ok(HeldOut {
        context: k,
        seed,
        decisions: source.decisions,
        summary,
    })
}

/// `launcher evaluate`: runs the evaluation, prints its summary, writes the CSV.
pub fn run_evaluate(args: &EvaluateArgs) -> Result<Evaluation> {
    let out = match &args.out {
        Some(p) => p.clone(),
        None => {
            let name = args
                .run_dir
                .canonicalize()
                .ok()
                .and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
                .unwrap_or_else(|| "run".into());
            PathBuf::from(format!("evaluate-{name}.csv"))
        }
    };
    let e = evaluate(
        &args.run_dir,
        args.contexts,
        args.seed,
        args.after_episodes,
        args.strategies.as_deref(),
        args.branch_calibration,
        args.threads,
        !args.quiet,
    )?;
    std::fs::write(&out, e.csv()).with_context(|| format!("writing {}", out.display()))?;
    print!("{}", e.report());
    println!("rows: {}", out.display());
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn correlation_of_pairs() {
        let c = correlation(&[(1.0, 2.0), (2.0, 4.0), (3.0, 6.5)]);
        assert!(c > 0.99, "{c}");
        let c = correlation(&[(1.0, 3.0), (2.0, 2.0), (3.0, 1.0)]);
        assert!((c + 1.0).abs() < 1e-12, "{c}");
        assert!(correlation(&[(1.0, 1.0), (2.0, 1.0), (3.0, 1.0)]).is_nan());
        assert!(correlation(&[(1.0, 1.0), (2.0, 2.0)]).is_nan());
        assert!(correlation(&[(1.0, 1.0), (f64::NAN, 2.0), (2.0, 2.0), (3.0, 3.0)]) > 0.8);
    }

    #[test]
    fn context_k_is_episode_0_of_a_run_with_seed_s_plus_k() {
        let sim = SimConfig::default();
        let (cfg, seed) = context_config(&sim, 1_000_000, 7);
        assert_eq!((cfg.seed, seed), (1_000_007, 1_000_007));
        assert_eq!(cfg.setup(seed), sim.setup(1_000_007));
    }
}
