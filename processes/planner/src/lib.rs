//! The planner process: holds the latest model of every stage (from the learner's model
//! updates), remembers finished episodes, and answers plan requests with stochastic DDP
//! over the chain of learned models. In lock-step it answers a request only once it
//! holds models trained on the samples the request says were sent (or after a timeout,
//! flagged). Until a stage's model is predictable it answers with random actions in
//! bounds, flagged exploratory.

#![warn(missing_docs)]

pub mod config;
pub mod memory;
pub mod node;
pub mod planning;

pub use node::run;

use anyhow::{Context, Result};
use clap::Parser;
use config::PlannerConfig;
use tasklevel_bus::Bus;
use tasklevel_process::CommonArgs;
use tasklevel_process::ProcessConfig;

/// Command line of the planner.
#[derive(Debug, Parser)]
#[command(
    name = "planner",
    about = "Serve plan requests with stochastic DDP over the learned sub-task models",
    long_about = "Joins the bus named by TASKLEVEL_BUS_PREFIX, subscribes to the learner's \
                  model updates and the episode summaries, and answers plan requests. \
                  Stops cleanly on SIGTERM/SIGINT. Exit status: 0 done, 1 runtime error, \
                  2 bad usage or config.",
    after_help = config::KEYS_HELP,
    mut_arg("config", |a| a.help(
        "TOML config file: the keys and their defaults are listed below; an unknown key is refused"
    )),
    mut_arg("run_dir", |a| a.help(
        "Run directory: the planner remembers finished episodes in `planner-episodes.jsonl` \
         there, and a restarted planner reads them back"
    ))
)]
pub struct Cli {
    /// `--config`, `--run-dir`, `-q/--quiet`, `--log-level`.
    #[command(flatten)]
    pub common: CommonArgs,
    /// Override `lock_step`: wait for models trained on every sample a request says
    /// was sent.
    #[arg(long, value_name = "BOOL")]
    pub lock_step: Option<bool>,
    /// Print the configuration (defaults, then the --config file, then the flags) as
    /// TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

impl Cli {
    /// The defaults, overridden by the `--config` file, overridden by the flags;
    /// validated.
    pub fn config(&self) -> Result<PlannerConfig> {
        let config = tasklevel_process::config::load(
            self.common.config.as_deref(),
            |c: &mut PlannerConfig| {
                if let Some(v) = self.lock_step {
                    c.lock_step = v;
                }
            },
            PlannerConfig::validate,
        )?;
        Ok(config)
    }
}

/// What the `planner` binary does with its command line: logging, the configuration,
/// then [`run`] on the bus until terminated (or print the configuration with
/// `--print-config`).
pub fn main(cli: Cli) -> Result<()> {
    tasklevel_process::init_logging(&cli.common);
    let config = cli.config()?;
    if cli.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let bus = Bus::from_env("planner").context("joining the bus")?;
    run(config, &bus, cli.common.run_dir.as_deref(), None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn flags_override_the_defaults() -> Result<()> {
        let c = Cli::try_parse_from(["planner", "-q", "--lock-step", "false", "--print-config"])?;
        assert!(c.common.quiet && c.print_config);
        let config = c.config()?;
        assert!(!config.lock_step);
        assert_eq!(
            config,
            PlannerConfig {
                lock_step: false,
                ..PlannerConfig::default()
            }
        );
        let c = Cli::try_parse_from(["planner"])?;
        assert!(!c.common.quiet && !c.print_config);
        assert_eq!(c.config()?, PlannerConfig::default());
        Ok(())
    }

    #[test]
    fn the_common_flags_and_a_bad_config_exit_2() -> Result<()> {
        let c = Cli::try_parse_from(["planner", "--run-dir", "r", "--log-level", "debug"])?;
        assert_eq!(c.common.run_dir, Some(PathBuf::from("r")));
        assert_eq!(c.common.log_level(), tasklevel_process::LogLevel::Debug);
        let dir = std::env::temp_dir().join(format!("planner-exit-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let file = dir.join("bad.toml");
        std::fs::write(&file, "search_budget = 0\n")?;
        let c = Cli::try_parse_from(["planner".as_ref(), "--config".as_ref(), file.as_os_str()])?;
        let e = c.config().expect_err("search_budget = 0 is refused");
        assert!(format!("{e:#}").contains("search_budget"), "{e:#}");
        assert_eq!(
            tasklevel_process::error_exit_code(&e),
            tasklevel_process::EXIT_BAD_USAGE
        );
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }
}
