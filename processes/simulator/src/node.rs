//! The simulator on the bus: its episodes talk to the planner and the learner through
//! [`tasklevel_episode::BusEpisodeIo`], the same code the hardware bridge drives a robot's
//! episodes with.

use crate::SimConfig;
use crate::episode::{
    BoxError, EpisodeIo, EpisodeOptions, EpisodeSummary, Transition, run_episode_io,
};
use anyhow::{Context, Result};
use std::path::Path;
use std::time::Duration;
use tasklevel_bus::Bus;
pub use tasklevel_episode::{BusEpisodeIo, BusOptions, request_seed, sender_journal_path};
use tasklevel_episode::{EpisodePeer, EpisodeTask};
use tasklevel_task::{Reward, Strategy, SubProcess};

/// The simulator's episode runner talking to the bus, with the task of the episode
/// under way (its reward and x0, sent with every plan request) and the flow-control
/// actions of the plan made after the move.
#[derive(Debug)]
pub struct SimulatorOnBus {
    /// The bus side.
    pub io: BusEpisodeIo,
    task: EpisodeTask,
    flow_actions: Vec<f64>,
}

impl SimulatorOnBus {
    /// A runner on `io` whose episodes may pour by `strategies`.
    pub fn new(io: BusEpisodeIo, strategies: Vec<Strategy>) -> Self {
        Self {
            io,
            task: EpisodeTask {
                strategies,
                ..EpisodeTask::default()
            },
            flow_actions: Vec::new(),
        }
    }
}

impl EpisodeIo for SimulatorOnBus {
    fn begin(&mut self, _episode: u64, reward: &Reward) -> Result<(), BoxError> {
        self.task.reward = *reward;
        self.task.initial_state.clear();
        self.flow_actions.clear();
        Ok(())
    }

    fn actions(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<Vec<f64>, BoxError> {
        if stage == SubProcess::Shake.index() {
            // Planned with the strategy after the move.
            return Ok(std::mem::take(&mut self.flow_actions));
        }
        if stage == 0 {
            // The grasp starts from x0.
            self.task.initial_state = state.to_vec();
        }
        Ok(self.io.plan(episode, stage, state, &self.task)?.action)
    }

    fn strategy(&mut self, episode: u64, x2: &[f64]) -> Result<Strategy, BoxError> {
        // With tipping alone there is nothing to choose (and no plan to wait for).
        if self.task.strategies == [Strategy::Tip] {
            return Ok(Strategy::Tip);
        }
        let plan = self.io.plan(episode, 2, x2, &self.task)?;
        self.flow_actions = plan.action;
        Ok(plan.strategy)
    }

    fn transition(&mut self, t: &Transition) -> Result<(), BoxError> {
        Ok(self.io.transition(t)?)
    }

    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError> {
        Ok(self.io.episode_end(&s.record)?)
    }
}

/// Bus options of a simulator with this config; with a run directory its plan journal
/// is kept there.
pub fn bus_options(
    cfg: &SimConfig,
    source: u32,
    lock_step: bool,
    plan_timeout: Duration,
    start_episode: u64,
    run_dir: Option<&Path>,
) -> BusOptions {
    BusOptions {
        source,
        lock_step,
        plan_timeout,
        start_episode,
        seed: cfg.seed,
        journal: run_dir.map(|d| sender_journal_path(d, source)),
    }
}

/// Runs the configured episodes on `bus`, starting at `opts.start_episode`, and returns
/// once every transition of them is acknowledged (or after a minute of waiting).
pub fn run(cfg: &SimConfig, bus: Bus, opts: BusOptions) -> Result<()> {
    let start = opts.start_episode;
    let mut io = SimulatorOnBus::new(BusEpisodeIo::connect(bus, opts)?, cfg.strategies.clone());
    run_episodes(cfg, start, &mut io)?;
    io.io.flush(Duration::from_secs(60))?;
    Ok(())
}

/// Runs episodes `start..cfg.episodes` (forever with 0 episodes) through `io`, with the
/// same episode seeds as standalone mode.
pub fn run_episodes(cfg: &SimConfig, start: u64, io: &mut dyn EpisodeIo) -> Result<()> {
    let mut k = start;
    while cfg.episodes == 0 || k < cfg.episodes {
        let opts = EpisodeOptions {
            index: k,
            record_dir: None,
        };
        let s = run_episode_io(&cfg.for_episode(k), cfg.episode_seed(k), &opts, io)
            .with_context(|| format!("episode {k}"))?;
        crate::log_episode(k, &s);
        k += 1;
    }
    Ok(())
}
