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
pub mod evaluate;
pub mod heldout;
pub mod hosts;
pub mod results;
mod run;
pub mod study;
mod supervise;

use anyhow::{Result, bail};
use clap::{Parser, Subcommand};
use results::EpisodeRow;
pub(crate) use run::run_with;
use std::path::PathBuf;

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
    /// Plan with a run's models on contexts it never saw, and measure.
    #[command(
        long_about = "Loads RUN_DIR's planner, model checkpoints (or the snapshot after \
                      --after-episodes N) and configs, and simulates N held-out contexts: \
                      context k is the one `simulator --standalone --config \
                      RUN_DIR/simulator.toml --seed S+k --episodes 1` draws. No exploration \
                      rule, no past episode replayed or used as a start (the \
                      nearest-context baseline alone replays the run's episodes). Prints \
                      the mean |poured - target|, spill, largest error, contexts above \
                      0.15 and the correlation of predicted J with the return; writes \
                      every context as CSV."
    )]
    Evaluate(evaluate::EvaluateArgs),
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
    /// State features: "compact", "compact_collision" or "redundant".
    #[arg(long, value_parser = feature_set_arg)]
    pub feature_set: Option<tasklevel_task::FeatureSet>,
    /// Target amount, fraction of the material to pour.
    #[arg(long)]
    pub target: Option<f64>,
    /// Planner waits for up-to-date models (true) or uses what it has (false).
    #[arg(long)]
    pub lock_step: Option<bool>,
    /// Do not echo the processes' logs (they still go to `<run dir>/logs/`).
    #[arg(short, long)]
    pub quiet: bool,
    /// Directory of the process binaries (default: next to the launcher).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    /// Restarts allowed per process before the run is aborted (default: the launch
    /// file's `max_restarts`).
    #[arg(long)]
    pub max_restarts: Option<u32>,
    /// The host of a multi-host launch file (`[hosts.<name>]`) whose part this launcher
    /// runs: its processes and a tunnel to the other hosts.
    #[arg(long, value_name = "NAME")]
    pub host: Option<String>,
    /// Print the launch file as the run would use it (the flags applied, every process
    /// table with the run-level keys filled in, all checked) as TOML, and exit.
    #[arg(long)]
    pub print_config: bool,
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
        Some(Command::Evaluate(args)) => {
            tasklevel_process::init_logging_with(args.quiet, cli.log_level);
            return evaluate::run_evaluate(args).map(drop);
        }
        None => {}
    }
    tasklevel_process::init_logging_with(cli.run.quiet, cli.log_level);
    let cli = cli.run;
    if cli.print_config {
        let launch = run::setup::load_launch(&cli)?;
        print!(
            "{}",
            run::setup::used_config_toml(&launch, &launch.process_tables())?
        );
        return Ok(());
    }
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
