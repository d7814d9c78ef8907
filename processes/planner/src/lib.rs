//! The planner process: holds the latest model of every stage (from the learner's model
//! updates), remembers finished episodes, and answers plan requests with stochastic DDP
//! over the chain of learned models. In lock-step it answers a request only once it
//! holds models trained on the samples the request says were sent (or after a timeout,
//! flagged). Until a stage's model is predictable it answers with random actions in
//! bounds, flagged exploratory.

#![warn(missing_docs)]

pub mod config;
pub mod memory;
pub mod planning;

use anyhow::{Context, Result};
use clap::Parser;
use config::PlannerConfig;
use memory::EpisodeMemory;
use planning::PlannerCore;
use std::path::Path;
use std::time::{Duration, Instant};
use tasklevel_bus::{BlobSubscriber, Bus, BusError, PendingPlan};
use tasklevel_msgs::{EPISODES, EpisodeSummary, PlanRequest, PlanResponse, model_service};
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

/// Parses the command line and runs until terminated (or prints the configuration with
/// `--print-config`).
pub fn main_with_args() -> Result<()> {
    let cli = Cli::parse();
    tasklevel_process::init_logging(&cli.common);
    let config = cli.config()?;
    if cli.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let bus = Bus::from_env("planner").context("joining the bus")?;
    run(&bus, config, cli.common.run_dir.as_deref(), None)
}

struct Waiting {
    plan: PendingPlan<PlanRequest, PlanResponse>,
    since: Instant,
}

/// Serves until SIGTERM/SIGINT (Ok) or until `max_requests` are answered (tests). With
/// `run_dir`, finished episodes are remembered there across restarts.
pub fn run(
    bus: &Bus,
    config: PlannerConfig,
    run_dir: Option<&Path>,
    max_requests: Option<u64>,
) -> Result<()> {
    let mut core = PlannerCore::new(config)?;
    let mut memory = match run_dir {
        Some(dir) => {
            let (memory, past) = EpisodeMemory::open(dir)?;
            for e in &past {
                core.remember(e);
            }
            if !past.is_empty() {
                tracing::info!(episodes = core.past_episodes(), "remembered past episodes");
            }
            Some(memory)
        }
        None => None,
    };
    let stages = core.spec.stages.len();
    // Listeners first, then the server that announces us.
    let mut models: Vec<BlobSubscriber> = (0..stages)
        .map(|n| bus.blob_subscriber(&model_service(n)))
        .collect::<Result<_, _>>()?;
    let mut episodes = bus.replaying_subscriber::<EpisodeSummary>(EPISODES)?;
    let mut server = bus.plan_server()?;
    let timeout = Duration::from_millis(core.config.lock_step_timeout_ms);
    let mut waiting: Vec<Waiting> = Vec::new();
    let mut answered = 0u64;
    tracing::info!(feature_set = %core.spec.feature_set, lock_step = core.config.lock_step, "planner ready");
    loop {
        let mut listeners = vec![server.listener(), episodes.listener()];
        listeners.extend(models.iter().map(|m| m.listener()));
        match bus.wait_any(&listeners, Duration::from_millis(100)) {
            Ok(_) => {}
            Err(BusError::Terminated) => {
                tracing::info!(answered, "terminated; stopping");
                return Ok(());
            }
            Err(e) => return Err(e.into()),
        }
        server.clear_events();
        episodes.clear_events();
        for (n, sub) in models.iter_mut().enumerate() {
            sub.clear_events();
            while let Some(r) = sub
                .try_recv_with(|h, bytes| core.accept_model(h, bytes).map(|new| (new, h.version)))?
            {
                match r {
                    Ok((true, v)) => tracing::debug!(stage = n, version = v, "model updated"),
                    Ok((false, _)) => {}
                    Err(e) => {
                        tracing::warn!(stage = n, error = %format!("{e:#}"), "model update refused")
                    }
                }
            }
        }
        while let Some(s) = episodes.try_recv()? {
            if core.remembers(s.header.episode) {
                // Replayed to a restarted planner, or re-sent by a restarted sender.
                tracing::debug!(episode = s.header.episode, "summary known already");
                continue;
            }
            let e = core.accept_episode(&s);
            if let Some(m) = memory.as_mut() {
                m.append(&e)?;
            }
        }
        while let Some(p) = server.try_recv()? {
            waiting.push(Waiting {
                plan: p,
                since: Instant::now(),
            });
        }
        let mut still = Vec::with_capacity(waiting.len());
        for w in waiting.drain(..) {
            let req = *w.plan.request();
            let ready = core.ready(&req);
            let late = w.since.elapsed()
                >= timeout.min(Duration::from_millis(req.deadline_ms.max(1) as u64));
            if !w.plan.client_waiting() {
                tracing::warn!(
                    episode = req.header.episode,
                    stage = req.header.stage,
                    "requester gave up; dropping request"
                );
                continue;
            }
            if !(ready || late) {
                still.push(w);
                continue;
            }
            if late && !ready {
                tracing::warn!(
                    episode = req.header.episode,
                    stage = req.header.stage,
                    "lock-step wait timed out; planning with the models at hand"
                );
            }
            let mut resp = core.answer(&req, late && !ready);
            resp.stats.wait_time_us = w.since.elapsed().as_micros() as u64;
            let kind = if resp.exploratory_stages != 0 {
                "exploratory"
            } else {
                "planned"
            };
            tracing::info!(
                episode = req.header.episode,
                stage = req.header.stage,
                kind,
                expected_return = format!("{:.4}", resp.expected_return),
                plan_ms = format!("{:.1}", resp.stats.plan_time_us as f64 / 1e3),
                "plan"
            );
            if let Err(e) = w.plan.respond(&server, resp) {
                tracing::warn!(error = %e, "could not send the plan");
            }
            answered += 1;
        }
        waiting = still;
        if max_requests.is_some_and(|m| answered >= m) {
            return Ok(());
        }
    }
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
