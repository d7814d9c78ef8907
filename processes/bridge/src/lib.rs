//! The hardware bridge: a real robot takes the simulator's place. On the bus the bridge
//! is indistinguishable from the simulator (it drives its episodes through the same
//! [`tasklevel_episode::BusEpisodeIo`]); on the other side it serves one robot at a time
//! over TCP, newline-delimited JSON ([`tasklevel_episode::robot`]).
//!
//! - [`config`]: the TOML config.
//! - [`session`]: the protocol's state machine and every check of a robot's message.
//! - [`node`]: the bridge on the bus ([`run`]).
//! - [`server`]: the TCP listener and the connection loop.

#![warn(missing_docs)]

pub mod config;
pub mod node;
pub mod server;
pub mod session;
#[cfg(test)]
mod tests;

pub use node::run;

use anyhow::{Context, Result};
use clap::Parser;
use config::BridgeConfig;
use std::net::TcpListener;
use std::path::Path;
use tasklevel_bus::Bus;
use tasklevel_process::CommonArgs;
use tasklevel_process::ProcessConfig;

/// Command line of the bridge.
#[derive(Debug, Parser)]
#[command(
    name = "bridge",
    about = "Hardware bridge: serve a robot over TCP (newline-delimited JSON) in the simulator's place on the bus",
    long_about = "Joins the bus named by TASKLEVEL_BUS_PREFIX exactly as the simulator does \
                  (plan requests, reliable transitions, episode summaries) and serves one \
                  robot at a time on the configured TCP address. The protocol is in \
                  README.md, \"Running on a robot\". Stops cleanly on SIGTERM/SIGINT and when \
                  the configured episodes are done. Exit status: 0 done, 1 runtime error, \
                  2 bad usage or config.",
    mut_arg("config", |a| a.help(
        "Configuration file (TOML; `bridge --print-config` shows every key)"
    )),
    mut_arg("run_dir", |a| a.help(
        "Run directory: the bridge writes the address it listens on to bridge.addr there"
    ))
)]
pub struct Cli {
    /// `--config`, `--run-dir`, `-q/--quiet`, `--log-level`.
    #[command(flatten)]
    pub common: CommonArgs,
    /// First episode index (a restarted bridge continues the run).
    #[arg(long, default_value_t = 0)]
    pub start_episode: u64,
    /// Overrides `listen` of the config (HOST:PORT; port 0 picks a free one).
    #[arg(long, value_name = "HOST:PORT")]
    pub listen: Option<String>,
    /// Print the configuration (defaults and the file's values) as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

/// What the `bridge` binary does with its command line: logging, the configuration, the
/// robot's listener, then [`run`] on the bus (or print the configuration with
/// `--print-config`).
pub fn main(cli: Cli) -> Result<()> {
    tasklevel_process::init_logging(&cli.common);
    let config = tasklevel_process::config::load(
        cli.common.config.as_deref(),
        |c: &mut BridgeConfig| {
            if let Some(l) = &cli.listen {
                c.listen.clone_from(l);
            }
        },
        BridgeConfig::validate,
    )?;
    if cli.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let run_dir = cli.common.run_dir.as_deref();
    let listener = bind(&config, run_dir)?;
    let bus = Bus::from_env("bridge").context("joining the bus")?;
    run(&config, bus, &listener, cli.start_episode, run_dir)
}

/// Binds the robot's listener, warns when it is reachable from the network, and writes
/// the bound address to `run_dir/bridge.addr`.
fn bind(config: &BridgeConfig, run_dir: Option<&Path>) -> Result<TcpListener> {
    let addr = config.listen_addr()?;
    let listener =
        TcpListener::bind(addr).with_context(|| format!("listening on {addr} for the robot"))?;
    let bound = listener.local_addr()?;
    if !bound.ip().is_loopback() {
        tracing::warn!(
            %bound,
            "listening on a non-loopback address: anyone who can reach it can drive the run (the protocol has no authentication)"
        );
    }
    tracing::info!(%bound, "waiting for a robot");
    if let Some(dir) = run_dir {
        let path = dir.join("bridge.addr");
        let tmp = dir.join("bridge.addr.tmp");
        std::fs::write(&tmp, format!("{bound}\n"))
            .and_then(|()| std::fs::rename(&tmp, &path))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(listener)
}
