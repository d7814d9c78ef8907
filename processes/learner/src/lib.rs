//! The learner process: keeps every transition durably, trains one model per stage and
//! publishes each new version, and acknowledges what it has stored (ARCHITECTURE.md, “Bird's-eye view”).
//!
//! - [`config`]: the TOML configuration and its defaults.
//! - [`transitions_log`]: the durable transition log (`transitions.log`).
//! - [`stage`]: dims check, the model of a stage, checkpoints.
//! - [`learner`]: the state without the bus (log, ack tracker, models, restart).
//! - [`coverage`]: how far a sample lies from the data a reused model learned first.
//! - [`node`]: the learner on the bus ([`run`]).
//! - [`replay`]: offline relearning of a recorded run with other settings.
//! - [`synthetic`]: deterministic transitions for tests and measurements.
//!
//! `learner --config FILE --run-dir DIR` serves on the bus of `TASKLEVEL_BUS_PREFIX`;
//! `learner --replay RUN_DIR [--config FILE] [--out DIR]` works offline.

#![warn(missing_docs)]

pub mod config;
pub mod coverage;
pub mod export;
pub mod learner;
pub mod node;
pub mod rejections;
pub mod replay;
pub mod stage;
pub mod synthetic;
pub mod transitions_log;

pub use config::{LearnerConfig, ModelChoice, NnPreset};
pub use learner::{Learner, LearnerError};
pub use node::run;

use anyhow::{Context, Result};
use clap::Parser;
use std::path::{Path, PathBuf};
use tasklevel_bus::Bus;
use tasklevel_models::ErrorTargets;
use tasklevel_process::CommonArgs;
use tasklevel_process::ProcessConfig;
use tasklevel_task::FeatureSet;

/// Command line of the `learner` binary.
#[derive(Debug, Parser)]
#[command(
    name = "learner",
    about = "Store transitions durably, learn one model per stage, publish the models (tasklevel)",
    long_about = "Serve mode (--run-dir): joins the bus named by TASKLEVEL_BUS_PREFIX, appends \
                  every transition to <run-dir>/transitions.log (fsynced before the ack), \
                  retrains the stage's model after every new sample, publishes it on \
                  tasklevel/models/<stage> and checkpoints it in <run-dir>/models/. A restart \
                  reloads log and checkpoints. Stops cleanly on SIGTERM/SIGINT.\n\n\
                  Replay mode (--replay RUN_DIR): rebuilds the models of a recorded run from \
                  its transition log with the given settings and reports per stage the \
                  prequential error, the calibration of the prequential predictions (outputs \
                  within ±1σ/±2σ) and the final training error (no bus). Replay once with \
                  --error-targets in_sample and once with prequential to compare the paper's \
                  error model with the out-of-sample one.\n\n\
                  Exit status: 0 done, 1 runtime error, 2 bad usage or config.",
    after_help = config::KEYS_HELP,
    mut_arg("config", |a| a.help(
        "TOML config file (keys below). In replay mode the default is RUN_DIR/learner.toml \
         when it exists"
    )),
    mut_arg("run_dir", |a| a
        .help("Run directory: transitions.log and models/ live here (serve mode)")
        .required_unless_present_any(["replay", "export", "print_config"])
        .conflicts_with("replay")),
    mut_arg("quiet", |a| a.help(
        "Only warnings and errors, and no replay progress bar (RUST_LOG overrides)"
    ))
)]
pub struct Cli {
    /// `--config`, `--run-dir` (required in serve mode), `-q/--quiet`, `--log-level`.
    #[command(flatten)]
    pub common: CommonArgs,
    /// Rebuild the models of RUN_DIR's transition log offline and report their errors.
    #[arg(long, value_name = "RUN_DIR")]
    pub replay: Option<PathBuf>,
    /// Replay output directory: replay.txt and models/ (default: replay.txt in RUN_DIR,
    /// models in RUN_DIR/replay-models). With --export: the CSV file (default stdout).
    #[arg(long, value_name = "DIR", conflicts_with = "run_dir")]
    pub out: Option<PathBuf>,
    /// Write RUN_DIR's transitions (or those of a transitions.log file) as CSV
    /// (episode, stage, source, seq, sim_time, x…, a…, y…) to --out or stdout, and exit.
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["run_dir", "replay"])]
    pub export: Option<PathBuf>,
    /// Replay only the transitions of the first N episodes: the models as the planner had
    /// them when it planned episode N.
    #[arg(long, value_name = "N", requires = "replay")]
    pub episodes: Option<u64>,
    /// With --replay: score the prequential predictions (error, calibration) from each
    /// stage's K-th sample on, counted from 1 (default 4, the first a model predicts).
    #[arg(long, value_name = "K", default_value_t = replay::PREQUENTIAL_FROM + 1, requires = "replay")]
    pub score_from: usize,
    /// Print the configuration (defaults, file and flags applied) as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Override `seed` (the run seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override `feature_set` (compact or redundant).
    #[arg(long)]
    pub feature_set: Option<FeatureSet>,
    /// Override `model`.
    #[arg(long, value_enum)]
    pub model: Option<ModelChoice>,
    /// Override `nn_preset`.
    #[arg(long, value_enum)]
    pub nn_preset: Option<NnPreset>,
    /// Override `error_targets` (in_sample, prequential or blend).
    #[arg(long, value_name = "MODE")]
    pub error_targets: Option<ErrorTargets>,
    /// Override `hidden` (hidden layer sizes), e.g. "64,64".
    #[arg(long, value_delimiter = ',')]
    pub hidden: Option<Vec<usize>>,
    /// Override `max_updates` (mini-batch updates per retrain).
    #[arg(long)]
    pub max_updates: Option<usize>,
    /// Override `min_samples` (samples from which a model is trained).
    #[arg(long)]
    pub min_samples: Option<usize>,
}

impl Cli {
    /// The config file (or defaults) with the flags applied, validated. `fallback` is
    /// read when no --config is given and it exists.
    pub fn config(&self, fallback: Option<&Path>) -> Result<LearnerConfig> {
        let path = self
            .common
            .config
            .clone()
            .or_else(|| fallback.filter(|p| p.is_file()).map(Path::to_path_buf));
        let c = tasklevel_process::config::load(
            path.as_deref(),
            |c: &mut LearnerConfig| {
                if let Some(v) = self.seed {
                    c.seed = v;
                }
                if let Some(v) = self.feature_set {
                    c.feature_set = v;
                }
                if let Some(v) = self.model {
                    c.model = v;
                }
                if let Some(v) = self.nn_preset {
                    c.nn_preset = v;
                }
                if let Some(v) = self.error_targets {
                    c.error_targets = v;
                }
                if let Some(v) = &self.hidden {
                    c.hidden = Some(v.clone());
                }
                if let Some(v) = self.max_updates {
                    c.max_updates = Some(v);
                }
                if let Some(v) = self.min_samples {
                    c.min_samples = v;
                }
            },
            LearnerConfig::validate,
        )?;
        if let Some(p) = path {
            tracing::debug!(file = %p.display(), "config read");
        }
        Ok(c)
    }
}

/// What the `learner` binary does with its command line: `--export`, `--replay`,
/// `--print-config`, or [`run`] on the bus until terminated.
pub fn main(cli: Cli) -> Result<()> {
    tasklevel_process::init_logging(&cli.common);
    if let Some(run_dir) = &cli.export {
        let records = export::read_records(run_dir)
            .with_context(|| format!("reading the transitions of {}", run_dir.display()))?;
        let csv = export::to_csv(&records);
        match &cli.out {
            Some(path) => {
                std::fs::write(path, csv).with_context(|| format!("writing {}", path.display()))?
            }
            None => {
                use std::io::Write as _;
                match std::io::stdout().lock().write_all(csv.as_bytes()) {
                    // A reader that stopped early (`| head`) wanted no more.
                    Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {}
                    r => r.context("writing the CSV to stdout")?,
                }
            }
        }
        return Ok(());
    }
    if let Some(run_dir) = &cli.replay {
        let config = cli.config(Some(&run_dir.join("learner.toml")))?;
        if cli.print_config {
            print!("{}", config.to_toml());
            return Ok(());
        }
        let report = replay::replay(
            run_dir,
            cli.out.as_deref(),
            &config,
            replay::ReplayOptions {
                episodes: cli.episodes,
                score_from: cli.score_from,
                progress: !cli.common.quiet,
            },
        )
        .with_context(|| format!("replaying {}", run_dir.display()))?;
        let table = report.table();
        print!("{table}");
        let (dir, _) = replay::out_paths(run_dir, cli.out.as_deref());
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("replay.txt");
        std::fs::write(&path, &table).with_context(|| format!("writing {}", path.display()))?;
        let csv = dir.join("calibration.csv");
        std::fs::write(&csv, report.calibration_csv())
            .with_context(|| format!("writing {}", csv.display()))?;
        tracing::info!(file = %path.display(), "replay report written");
        return Ok(());
    }
    let config = cli.config(None)?;
    if cli.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let run_dir = cli
        .common
        .run_dir
        .as_deref()
        .ok_or_else(|| tasklevel_process::usage_error("--run-dir is required in serve mode"))?;
    // Load first, then join the bus (as `node::open` says).
    let learner = node::open(config, run_dir)?;
    let bus = Bus::from_env("learner").context("joining the bus")?;
    node::serve(learner, &bus)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serve_and_replay_command_lines() {
        let c = Cli::try_parse_from(["learner", "--config", "c.toml", "--run-dir", "r", "-q"])
            .expect("serve");
        assert!(c.common.quiet && c.replay.is_none());
        let c = Cli::try_parse_from([
            "learner",
            "--replay",
            "r",
            "--out",
            "o",
            "--model",
            "lwr",
            "--hidden",
            "8,4",
            "--nn-preset",
            "online",
            "--error-targets",
            "in_sample",
        ])
        .expect("replay");
        let cfg = c.config(None).expect("config");
        assert_eq!(cfg.model, ModelChoice::Lwr);
        assert_eq!(cfg.nn_preset, NnPreset::Online);
        assert_eq!(cfg.error_targets, ErrorTargets::InSample);
        assert!(Cli::try_parse_from(["learner", "--replay", "r", "--error-targets", "x"]).is_err());
        assert_eq!(cfg.hidden, Some(vec![8, 4]));
        assert!(Cli::try_parse_from(["learner"]).is_err(), "needs a mode");
        assert!(Cli::try_parse_from(["learner", "--run-dir", "r", "--replay", "r"]).is_err());
        assert!(Cli::try_parse_from(["learner", "--run-dir", "r", "--out", "o"]).is_err());
        assert!(Cli::try_parse_from(["learner", "--print-config"]).is_ok());
        assert!(Cli::try_parse_from(["learner", "--export", "r"]).is_ok());
        assert!(Cli::try_parse_from(["learner", "--export", "r", "--run-dir", "r"]).is_err());
        let c = Cli::try_parse_from(["learner", "--replay", "r", "--log-level", "trace"])
            .expect("replay with a log level");
        assert_eq!(c.common.log_level(), tasklevel_process::LogLevel::Trace);
        assert!(c.common.run_dir.is_none());
    }

    #[test]
    fn a_bad_config_file_exits_2() {
        let c = Cli::try_parse_from([
            "learner",
            "--config",
            "/nonexistent/l.toml",
            "--run-dir",
            "r",
        ])
        .expect("parse");
        let e = c.config(None).expect_err("no such file");
        assert!(format!("{e:#}").contains("/nonexistent/l.toml"), "{e:#}");
        assert_eq!(
            tasklevel_process::error_exit_code(&e),
            tasklevel_process::EXIT_BAD_USAGE
        );
    }

    #[test]
    fn every_config_key_is_documented_in_the_help() {
        let c = LearnerConfig {
            hidden: Some(vec![1]),
            max_updates: Some(1),
            ..LearnerConfig::default()
        };
        let table: toml::Table = toml::from_str(&c.to_toml()).expect("toml");
        for key in table.keys() {
            assert!(
                config::KEYS_HELP.contains(&format!("  {key} = ")),
                "{key} is missing from KEYS_HELP"
            );
        }
    }
}
