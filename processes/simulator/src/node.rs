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
use tasklevel_task::Reward;

/// The simulator's episode runner talking to the bus, with the task of the episode
/// under way (its reward and x0, sent with every plan request).
#[derive(Debug)]
pub struct SimulatorOnBus(pub BusEpisodeIo, pub EpisodeTask);

impl SimulatorOnBus {
    /// A runner on `io`.
    pub fn new(io: BusEpisodeIo) -> Self {
        Self(io, EpisodeTask::default())
    }
}

impl EpisodeIo for SimulatorOnBus {
    fn begin(&mut self, _episode: u64, reward: &Reward) -> Result<(), BoxError> {
        self.1 = EpisodeTask {
            reward: *reward,
            initial_state: Vec::new(),
        };
        Ok(())
    }

    fn actions(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<Vec<f64>, BoxError> {
        if stage == 0 {
            // The grasp starts from x0.
            self.1.initial_state = state.to_vec();
        }
        Ok(self.0.plan(episode, stage, state, &self.1)?.action)
    }

    fn transition(&mut self, t: &Transition) -> Result<(), BoxError> {
        Ok(self.0.transition(t)?)
    }

    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError> {
        Ok(self.0.episode_end(&s.record)?)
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
    ensure_plannable(cfg)?;
    let start = opts.start_episode;
    let mut io = SimulatorOnBus::new(BusEpisodeIo::connect(bus, opts)?);
    run_episodes(cfg, start, &mut io)?;
    io.0.flush(Duration::from_secs(60))?;
    Ok(())
}

/// Refuses a strategy the planner cannot plan: it plans tipping only, so shaking runs in
/// standalone mode and in sweeps.
pub fn ensure_plannable(cfg: &SimConfig) -> Result<()> {
    anyhow::ensure!(
        cfg.strategies == [tasklevel_task::Strategy::Tip],
        "strategies = {:?}: the planner plans tipping only; shaking runs in standalone mode \
         and in sweeps",
        cfg.strategies.iter().map(|s| s.name()).collect::<Vec<_>>()
    );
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
