//! The launcher: reads a launch file, creates the run directory, picks a unique bus
//! prefix, starts every process, prefixes and collects their logs, shows episode
//! progress, restarts a process that dies (bounded), and at the end (or on Ctrl-C)
//! stops everything cleanly, removes its bus files, and writes `episodes.csv`, the
//! learning curve and a summary table. `launcher study` runs many such runs (see
//! [`study`]).

#![warn(missing_docs)]

pub mod chaos;
pub mod compare;
pub mod config;
pub mod results;
pub mod study;
mod supervise;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use config::LaunchFile;
use indicatif::{ProgressBar, ProgressStyle};
use results::{CsvWriter, EpisodeRow};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use supervise::{Exit, Supervisor};
use tasklevel_bus::{Bus, BusError};
use tasklevel_msgs::{EPISODES, EpisodeSummary};

/// Command line of the launcher: one run (`launcher [LAUNCH_FILE] [flags]`) or a study
/// (`launcher study NAME_OR_FILE [flags]`).
#[derive(Debug, Parser)]
#[command(
    name = "launcher",
    about = "Start a tasklevel run: simulator (or bridge), learner and planner on one bus",
    long_about = "Reads a launch file (TOML), creates a run directory, starts every process \
                  on a fresh iceoryx2 prefix, shows progress, and writes episodes.csv, \
                  learning_curve.png/.svg and a summary when the episodes are done. \
                  Flags override the launch file's [run] table. \
                  `launcher study NAME` runs a study instead (see `launcher study --help`), \
                  `launcher chaos` a run with processes killed at random against the \
                  undisturbed one (see `launcher chaos --help`).",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    /// A subcommand; `None` runs the launch file of `run`.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// The launcher's own log level: error, warn, info (default), debug or trace;
    /// overrides --quiet, and `RUST_LOG`, when set, overrides both. With a subcommand it
    /// goes after it (`launcher study NAME --log-level debug`). The processes log at
    /// their default level, or as `RUST_LOG` says.
    #[arg(
        long,
        value_name = "LEVEL",
        value_enum,
        global = true,
        hide_possible_values = true
    )]
    pub log_level: Option<tasklevel_process::LogLevel>,
    /// The flags of a run (used when there is no subcommand).
    #[command(flatten)]
    pub run: RunArgs,
}

/// Subcommands of the launcher.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run every config of a study file over its seeds and write a report.
    #[command(
        long_about = "Reads a study file (TOML: a base launch file, configs that modify it, \
                      seeds, episodes), validates every config, runs each (config, seed) as \
                      its own launcher run, PARALLEL at a time, and writes a report directory: \
                      study.toml, runs/, episodes.csv, runs.csv, summary.csv/.txt and \
                      curves.png/.svg. Flags override the file's [study] table."
    )]
    Study(study::StudyArgs),
    /// Run a launch file twice with one seed, once with processes killed at random, and
    /// compare.
    #[command(
        long_about = "Runs the launch file undisturbed, then again with the same seed while a \
                      seeded schedule SIGKILLs the learner, the planner and the simulator \
                      (KILLS in all, each after a random episode and delay). Prints the kills, \
                      the restarts, the transitions lost and stored twice, and whether \
                      episodes.csv (timing and restart columns aside), the transition log and \
                      the model checkpoints equal the undisturbed run's; exits non-zero \
                      unless all hold. Writes both runs, schedule.csv, kills.csv and \
                      chaos.txt to the report directory."
    )]
    Chaos(chaos::ChaosArgs),
    /// Compare the plan methods (ddp, grid, random, cem) over one run's checkpoints.
    #[command(
        long_about = "Loads RUN_DIR's model checkpoints and configs, builds one planner per \
                      method with exploration and the keep-best rule off and no past \
                      episodes, runs the same simulated episodes with each (stage 1 planned \
                      again from the observed x1), prints per method the mean |poured - \
                      target|, spill, return, predicted J and the median time per plan, and \
                      writes every (method, episode) row as CSV."
    )]
    ComparePlanners(compare::CompareArgs),
}

/// The flags of one run.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Launch file (TOML: a `[run]` table and one table per process).
    #[arg(default_value = "launch/default.toml")]
    pub launch_file: PathBuf,
    /// Run directory (default: `<runs_dir>/<name>-seed<seed>-<unix time>`).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Seed of the run: every random source derives from it.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Episodes to run.
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Model of every stage: "nn" (stochastic neural network) or "lwr" (locally
    /// weighted regression).
    #[arg(long, value_enum, hide_possible_values = true)]
    pub model: Option<tasklevel_learner::ModelChoice>,
    /// State features: "compact" or "redundant".
    #[arg(long, value_parser = feature_set_arg)]
    pub feature_set: Option<tasklevel_task::FeatureSet>,
    /// Target amount, fraction of the material to pour.
    #[arg(long)]
    pub target: Option<f64>,
    /// Planner waits for up-to-date models (true) or uses what it has (false).
    #[arg(long)]
    pub lock_step: Option<bool>,
    /// Do not echo the processes' logs (they still go to `<run dir>/logs/`).
    #[arg(long)]
    pub quiet: bool,
    /// Directory of the process binaries (default: next to the launcher).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    /// Restarts allowed per process before the run is aborted (default: the launch
    /// file's `max_restarts`).
    #[arg(long)]
    pub max_restarts: Option<u32>,
}

/// `--feature-set`: the names of the launch file's `[run] feature_set`, read by the same
/// serde rules (so the flag and the file accept exactly the same values).
fn feature_set_arg(s: &str) -> Result<tasklevel_task::FeatureSet, String> {
    config::parse_name(s).map_err(|e| e.to_string())
}

pub(crate) fn unix_time() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// The run directory (canonical path).
    pub run_dir: PathBuf,
    /// The rows written to episodes.csv, in episode order.
    pub rows: Vec<EpisodeRow>,
    /// The run was stopped by SIGINT/SIGTERM before all its episodes were in.
    pub interrupted: bool,
    /// Restarts by process.
    pub restarts: std::collections::BTreeMap<String, u32>,
}

/// The episode summaries arriving on the bus, turned into rows of episodes.csv.
struct Summaries<'a> {
    sub: &'a mut tasklevel_bus::Subscriber<EpisodeSummary>,
    decision: &'a [(usize, usize)],
    csv: &'a mut CsvWriter,
    bar: &'a ProgressBar,
}

impl Summaries<'_> {
    /// Takes every summary waiting; a summary of an episode already in `rows` (sent
    /// again by a restarted source) is dropped.
    fn take(&mut self, rows: &mut Vec<EpisodeRow>, restarts: u32) -> Result<()> {
        while let Some(s) = self.sub.try_recv()? {
            if s.header.episode < rows.len() as u64 {
                tracing::debug!(
                    episode = s.header.episode,
                    "a summary of an episode already in episodes.csv arrived again; dropped"
                );
                continue;
            }
            let mut row = EpisodeRow::from_summary(&s, self.decision);
            row.restarts = restarts;
            self.csv.append(&row)?;
            let kind = if row.exploratory != 0 {
                "explore"
            } else {
                "planned"
            };
            self.bar.set_message(format!(
                "last return {:.3} (poured {:.3}, spilled {:.3}, {kind})",
                row.episode_return, row.poured, row.spilled
            ));
            self.bar.inc(1);
            tracing::info!(
                episode = row.episode,
                ret = format!("{:.4}", row.episode_return),
                poured = format!("{:.3}", row.poured),
                spilled = format!("{:.3}", row.spilled),
                predicted = format!("{:.4}", row.predicted_return),
                kind,
                "episode"
            );
            rows.push(row);
        }
        Ok(())
    }
}

/// Parses the command line and runs.
pub fn main_with_args() -> Result<()> {
    let cli = Cli::parse();
    match &cli.command {
        Some(Command::Study(args)) => {
            tasklevel_process::init_logging_with(args.quiet, cli.log_level);
            return study::run_study(args).map(drop);
        }
        Some(Command::Chaos(args)) => {
            tasklevel_process::init_logging_with(args.quiet, cli.log_level);
            return chaos::run_chaos(args).map(drop);
        }
        Some(Command::ComparePlanners(args)) => {
            tasklevel_process::init_logging_with(args.quiet, cli.log_level);
            return compare::run_compare(args).map(drop);
        }
        None => {}
    }
    tasklevel_process::init_logging_with(cli.run.quiet, cli.log_level);
    let cli = cli.run;
    let outcome = run(&cli)?;
    if outcome.interrupted {
        bail!(
            "run interrupted; partial results in {}",
            outcome.run_dir.display()
        );
    }
    Ok(())
}

/// Runs the launch file of `cli` to the end.
pub fn run(cli: &RunArgs) -> Result<RunOutcome> {
    run_with(cli, None)
}

/// Runs the launch file of `cli` to the end, killing processes on `chaos`'s schedule.
pub(crate) fn run_with(cli: &RunArgs, chaos: Option<&mut chaos::KillPlan>) -> Result<RunOutcome> {
    let mut launch = LaunchFile::load(&cli.launch_file)?;
    let r = &mut launch.run;
    if let Some(v) = cli.seed {
        r.seed = v;
    }
    if let Some(v) = cli.episodes {
        r.episodes = v;
    }
    if let Some(v) = cli.model {
        r.model = v;
    }
    if let Some(v) = cli.feature_set {
        r.feature_set = v;
    }
    if let Some(v) = cli.target {
        r.target = v;
    }
    if let Some(v) = cli.lock_step {
        r.lock_step = v;
    }
    launch.validate()?;
    launch.check_process_tables()?;
    let run = launch.run.clone();

    let run_dir = cli.run_dir.clone().unwrap_or_else(|| {
        run.runs_dir
            .join(format!("{}-seed{}-{}", run.name, run.seed, unix_time()))
    });
    std::fs::create_dir_all(run_dir.join("logs"))
        .with_context(|| format!("creating run directory {}", run_dir.display()))?;
    let run_dir = run_dir.canonicalize()?;
    let tables = launch.process_tables();
    write_used_config(&run_dir, &launch, &tables)?;

    let prefix = tasklevel_bus::unique_prefix("run");
    let bin_dir = match &cli.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("launcher binary has no directory")?
            .to_path_buf(),
    };
    tracing::info!(run_dir = %run_dir.display(), prefix = %prefix, episodes = run.episodes, "starting run");

    let bus = Bus::open(&prefix, "launcher")?;
    let mut episodes_sub = bus.replaying_subscriber::<EpisodeSummary>(EPISODES)?;

    let spec =
        tasklevel_task::chain_spec(run.feature_set, &tasklevel_task::ActionBounds::default());
    let decision: Vec<(usize, usize)> = spec
        .decision_stages()
        .into_iter()
        .map(|n| (n, spec.stages[n].action_dim))
        .collect();
    let action_names: Vec<String> = decision
        .iter()
        .flat_map(|&(n, _)| spec.stages[n].action_names.clone())
        .collect();
    let mut csv = CsvWriter::create(&run_dir.join("episodes.csv"), &action_names)?;

    let bar = if cli.quiet {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(run.episodes);
        b.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} episodes  {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b
    };

    let mut sup = Supervisor::new(&bin_dir, &run_dir, &prefix, bar.clone(), cli.quiet);
    for (name, _) in &tables {
        sup.start(name, &[])?;
    }
    let source = launch.episode_source().to_string();

    let mut rows: Vec<EpisodeRow> = Vec::new();
    let mut interrupted = false;
    let mut source_done_at: Option<Instant> = None;
    let mut all_in_at: Option<Instant> = None;
    // Processes that died, with the time their restart is due.
    let mut restarts_due: Vec<(Instant, String)> = Vec::new();
    let mut chaos = chaos;
    let max_restarts = cli.max_restarts.unwrap_or(run.max_restarts);
    let mut summaries = Summaries {
        sub: &mut episodes_sub,
        decision: &decision,
        csv: &mut csv,
        bar: &bar,
    };
    let result: Result<()> = (|| {
        loop {
            let wait = if chaos.is_some() || !restarts_due.is_empty() {
                Duration::from_millis(10)
            } else {
                Duration::from_millis(200)
            };
            match bus.wait_any(&[summaries.sub.listener()], wait) {
                Ok(_) => summaries.sub.clear_events(),
                Err(BusError::Terminated) => {
                    interrupted = true;
                    supervise::say(&bar, "interrupted: stopping all processes");
                    return Ok(());
                }
                Err(e) => return Err(e.into()),
            }
            summaries.take(&mut rows, sup.total_restarts())?;
            if rows.len() as u64 >= run.episodes {
                // Every summary is in; the source exits once the learner has acked its
                // last transitions (stopping everyone now could lose them).
                if source_done_at.is_some() {
                    return Ok(());
                }
                let t = all_in_at.get_or_insert_with(Instant::now);
                if t.elapsed() > Duration::from_secs(30) {
                    tracing::warn!(%source, "still running 30 s after the last episode; stopping it");
                    return Ok(());
                }
            }
            if let Some(plan) = chaos.as_deref_mut() {
                plan.kill_due(&mut sup, rows.len(), &bar);
            }
            for exit in sup.poll_exits()? {
                match exit {
                    Exit::Clean(name) if name == source => {
                        source_done_at.get_or_insert_with(Instant::now);
                    }
                    Exit::Clean(name) => {
                        bail!(
                            "{name} exited before the run ended; see {}/logs/{name}.log",
                            run_dir.display()
                        )
                    }
                    Exit::Failed(name, why, lived) => {
                        if sup.restarts(&name) >= max_restarts {
                            bail!(
                                "{name} failed ({why}) and was restarted {max_restarts} times \
                                 already; see {}/logs/{name}.log",
                                run_dir.display()
                            );
                        }
                        let delay = sup.restart_delay(&name, &why, lived);
                        supervise::say(
                            &bar,
                            format!(
                                "{name} failed ({why}); restarting in {:.1} s",
                                delay.as_secs_f64()
                            ),
                        );
                        tracing::warn!(process = %name, %why, delay_s = delay.as_secs_f64(), "restarting");
                        restarts_due.push((Instant::now() + delay, name));
                    }
                }
            }
            let now = Instant::now();
            let (due, later): (Vec<_>, Vec<_>) =
                restarts_due.drain(..).partition(|(t, _)| *t <= now);
            restarts_due = later;
            for (_, name) in due {
                let extra: Vec<String> = if name == source {
                    // Every summary the source sent before it died is in the subscriber's
                    // queue: take them, so it restarts at the first episode not finished.
                    summaries.take(&mut rows, sup.total_restarts())?;
                    vec!["--start-episode".into(), rows.len().to_string()]
                } else {
                    vec![]
                };
                let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
                sup.start(&name, &extra)?;
            }
            if let Some(t) = source_done_at {
                // The source is done; give the last summaries a moment to arrive.
                if t.elapsed() > Duration::from_secs(5) {
                    bail!(
                        "{source} finished but only {} of {} episode summaries arrived",
                        rows.len(),
                        run.episodes
                    );
                }
            }
        }
    })();
    let restarts = sup.all_restarts();
    bar.finish_and_clear();
    sup.stop_all(Duration::from_secs(10));
    drop(episodes_sub);
    drop(bus);
    match tasklevel_bus::remove_bus_files(&prefix) {
        Ok(n) => tracing::debug!(removed = n, "bus files removed"),
        Err(e) => tracing::warn!(error = %e, "could not remove bus files"),
    }
    if !rows.is_empty() {
        results::plot_learning_curve(&run_dir, &rows)?;
    }
    let table = results::summary_table(&rows);
    std::fs::write(run_dir.join("summary.txt"), &table)?;
    println!("{table}");
    println!("run directory: {}", run_dir.display());
    result?;
    Ok(RunOutcome {
        run_dir,
        rows,
        interrupted,
        restarts,
    })
}

fn write_used_config(
    run_dir: &std::path::Path,
    launch: &LaunchFile,
    tables: &[(String, toml::Table)],
) -> Result<()> {
    let mut all = toml::Table::new();
    all.insert(
        "run".into(),
        toml::Value::try_from(&launch.run).context("serialising [run]")?,
    );
    for (name, t) in tables {
        all.insert(name.clone(), toml::Value::Table(t.clone()));
        std::fs::write(
            run_dir.join(format!("{name}.toml")),
            toml::to_string_pretty(t)?,
        )?;
    }
    std::fs::write(run_dir.join("launch.toml"), toml::to_string_pretty(&all)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_launch_file_and_a_study_parse_side_by_side() {
        let cli = Cli::try_parse_from(["launcher", "x.toml", "--seed", "3"]).expect("run form");
        assert!(cli.command.is_none());
        assert_eq!(cli.run.launch_file, PathBuf::from("x.toml"));
        assert_eq!(cli.run.seed, Some(3));
        let cli = Cli::try_parse_from(["launcher"]).expect("bare");
        assert_eq!(cli.run.launch_file, PathBuf::from("launch/default.toml"));
        let cli = Cli::try_parse_from([
            "launcher",
            "study",
            "smoke",
            "--seeds",
            "1,2",
            "--parallel",
            "1",
        ])
        .expect("study form");
        let Some(Command::Study(s)) = cli.command else {
            panic!("not a study: {cli:?}");
        };
        assert_eq!(
            (s.study.as_str(), s.seeds, s.parallel),
            ("smoke", Some(vec![1, 2]), Some(1))
        );
        assert!(Cli::try_parse_from(["launcher", "study", "smoke", "--seed", "1"]).is_err());
    }

    #[test]
    fn log_level_goes_with_a_run_or_after_a_subcommand() {
        use tasklevel_process::LogLevel;
        let cli = Cli::try_parse_from(["launcher", "x.toml", "--log-level", "debug", "--quiet"])
            .expect("run form");
        assert_eq!(cli.log_level, Some(LogLevel::Debug));
        assert!(cli.run.quiet);
        let cli = Cli::try_parse_from(["launcher", "study", "smoke", "--log-level", "trace"])
            .expect("after the subcommand");
        assert_eq!(cli.log_level, Some(LogLevel::Trace));
        assert_eq!(
            Cli::try_parse_from(["launcher"]).expect("bare").log_level,
            None
        );
        assert!(Cli::try_parse_from(["launcher", "--log-level", "loud"]).is_err());
    }
}
