//! The bridge on the bus: drives the robot's episodes through the same
//! [`BusEpisodeIo`] as the simulator (plan requests, reliable transitions, episode
//! summaries), serving one robot at a time on the listener.

use crate::config::BridgeConfig;
use crate::server;
use crate::session::{RunSettings, Session};
use anyhow::Result;
use std::net::TcpListener;
use std::path::Path;
use std::time::Duration;
use tasklevel_bus::Bus;
use tasklevel_episode::{BusEpisodeIo, BusOptions};

/// Runs the bridge's episodes from `start_episode` on `bus` until they are done (or it
/// is stopped), with the robot connecting on `listener`; with `run_dir`, the sender's
/// journal is kept there.
pub fn run(
    config: &BridgeConfig,
    bus: Bus,
    listener: &TcpListener,
    start_episode: u64,
    run_dir: Option<&Path>,
) -> Result<()> {
    let opts = BusOptions {
        source: config.source,
        lock_step: true,
        plan_timeout: Duration::from_secs_f64(config.plan_timeout_s),
        start_episode,
        seed: config.seed,
        journal: run_dir.map(|d| tasklevel_episode::sender_journal_path(d, config.source)),
    };
    let mut io = BusEpisodeIo::connect(bus, opts)?;
    let mut session = Session::new(
        RunSettings {
            feature_set: config.feature_set,
            bounds: config.bounds.clone(),
            reward: tasklevel_task::Reward {
                target: config.target,
                weights: config.reward,
            },
            episodes: config.episodes,
            strategies: config.strategies.clone(),
        },
        start_episode,
    );
    if config.episodes > 0 && start_episode >= config.episodes {
        tracing::info!("every episode of the run is done already");
        return Ok(());
    }
    server::serve(
        listener,
        &mut session,
        &mut io,
        Duration::from_secs_f64(config.robot_timeout_s),
    )?;
    io.flush(Duration::from_secs(60))?;
    tracing::info!(next_episode = session.next_episode(), "bridge done");
    Ok(())
}
