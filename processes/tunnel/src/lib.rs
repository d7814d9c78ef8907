//! The tunnel: carries chosen bus services between this host's iceoryx2 bus and Zenoh,
//! so the processes of one run can sit on several machines without knowing it.
//!
//! Streams keep their senders' (source, seq), so transitions stay reliable end to end:
//! the learner's acks travel back the same way, a sender re-sends what no ack covers
//! (after a dropped link or a restarted tunnel), and the learner's duplicate check keeps
//! the re-sends out of its log. Every payload is checked against the contract on entry.
//! One thread forwards the exported streams ([`outbound`]), one the imported ones
//! ([`inbound`]), one the plan requests ([`plans`]); each has a bus node of its own
//! (iceoryx2 ports stay on the thread that made them).

#![warn(missing_docs)]

pub mod config;
mod inbound;
pub mod link;
mod outbound;
mod plans;

use anyhow::{Context, Result, anyhow};
use clap::Parser;
pub use config::{Service, TunnelConfig};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use tasklevel_bus::{Bus, BusError};
use tasklevel_process::{CommonArgs, ProcessConfig};
use zenoh::Wait;

/// A Zenoh queryable with the default (FIFO channel) handler.
pub(crate) type StateQueryable =
    zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// Command line of the tunnel.
#[derive(Debug, Parser)]
#[command(
    name = "tunnel",
    about = "Carry bus services between this host's iceoryx2 bus and other hosts over Zenoh",
    long_about = "Joins the bus named by TASKLEVEL_BUS_PREFIX and a Zenoh session (a peer on \
                  the TCP endpoints of the config), and carries the config's services: \
                  `export` from the local bus to Zenoh, `import` from Zenoh to the local bus, \
                  on the key expressions tasklevel/<run>/<service>. The launcher starts one \
                  per host of a multi-host launch file. Stops cleanly on SIGTERM/SIGINT. \
                  Exit status: 0 done, 1 runtime error, 2 bad usage or config.",
    after_help = "Config keys (TOML): run = \"default\", export = [], import = [] (services: \
                  transitions, acks, episodes, models, plans), listen = [], connect = [] \
                  (endpoints tcp/<host>:<port>), stages = 4.",
    mut_arg("run_dir", |a| a.help("Run directory (unused: the tunnel keeps nothing)"))
)]
pub struct Cli {
    /// `--config`, `--run-dir`, `-q/--quiet`, `--log-level`.
    #[command(flatten)]
    pub common: CommonArgs,
    /// Print the configuration (defaults, then the --config file) as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

/// What the `tunnel` binary does with its command line.
pub fn main(cli: Cli) -> Result<()> {
    tasklevel_process::init_logging(&cli.common);
    let config = tasklevel_process::config::load(
        cli.common.config.as_deref(),
        |_: &mut TunnelConfig| {},
        TunnelConfig::validate,
    )?;
    if cli.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let prefix = tasklevel_bus::prefix_from_env().context("joining the bus")?;
    run(&config, &prefix)
}

/// Set by the first thread that ends; the others see it within 100 ms and end too.
#[derive(Debug, Default)]
pub(crate) struct Stop(AtomicBool);

impl Stop {
    pub(crate) fn set(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
    pub(crate) fn is_set(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// `Ok(true)` once SIGTERM/SIGINT came (a bus wait says so), `Ok(false)` when the wait
/// just ended, the error of a broken bus.
pub(crate) fn terminated<T>(wait: Result<T, BusError>) -> Result<bool> {
    match wait {
        Ok(_) => Ok(false),
        Err(BusError::Terminated) => Ok(true),
        Err(e) => Err(e.into()),
    }
}

/// Payloads carried and refused, for the log.
#[derive(Debug, Default)]
pub(crate) struct Counts {
    out: AtomicU64,
    inward: AtomicU64,
    refused: AtomicU64,
}

impl Counts {
    pub(crate) fn out(&self, n: u64) {
        self.out.fetch_add(n, Ordering::Relaxed);
    }
    pub(crate) fn inward(&self, n: u64) {
        self.inward.fetch_add(n, Ordering::Relaxed);
    }
    pub(crate) fn refused(&self) {
        self.refused.fetch_add(1, Ordering::Relaxed);
    }
}

/// One direction of the tunnel in a thread with a bus node of its own (named `name`);
/// when it ends, for any reason, it sets `stop` for the others.
fn part<'scope, 'env>(
    scope: &'scope std::thread::Scope<'scope, 'env>,
    prefix: &'env str,
    stop: &'env Stop,
    name: &'static str,
    work: impl FnOnce(&Bus) -> Result<()> + Send + 'scope,
) -> (
    &'static str,
    std::thread::ScopedJoinHandle<'scope, Result<()>>,
) {
    let handle = scope.spawn(move || {
        let result = Bus::open(prefix, name)
            .map_err(anyhow::Error::from)
            .and_then(|bus| work(&bus));
        stop.set();
        result
    });
    (name, handle)
}

/// Carries `config`'s services between the bus of `prefix` and Zenoh until
/// SIGTERM/SIGINT (or until one direction fails: its error is returned).
pub fn run(config: &TunnelConfig, prefix: &str) -> Result<()> {
    let session = link::open_session(config)?;
    tracing::info!(
        run = %config.run,
        export = ?config.export,
        import = ?config.import,
        listen = ?config.listen,
        connect = ?config.connect,
        "tunnel up"
    );
    let stop = Stop::default();
    let counts = Counts::default();
    let result = std::thread::scope(|scope| -> Result<()> {
        let (session, stop, counts) = (&session, &stop, &counts);
        let mut threads = Vec::new();
        if config.import.iter().any(|&s| s != Service::Plans) {
            threads.push(part(scope, prefix, stop, "tunnel-in", move |bus| {
                inbound::Inbound::open(bus, session, config)?.run(bus, stop, counts)
            }));
        }
        if config.import.contains(&Service::Plans) {
            threads.push(part(scope, prefix, stop, "tunnel-plans", move |bus| {
                plans::serve_remote_planner(bus, session, &config.run, stop, counts)
            }));
        }
        if config.export.contains(&Service::Plans) {
            threads.push(part(scope, prefix, stop, "tunnel-plans", move |bus| {
                plans::answer_remote_requests(bus, session, &config.run, stop, counts)
            }));
        }
        if config.export.iter().any(|&s| s != Service::Plans) {
            threads.push(part(scope, prefix, stop, "tunnel-out", move |bus| {
                outbound::Outbound::open(bus, session, config)?.run(bus, stop, counts)
            }));
        }
        let mut first_error = None;
        for (name, t) in threads {
            let result = t
                .join()
                .map_err(|_| anyhow!("the {name} thread panicked"))
                .and_then(|r| r.with_context(|| format!("tunnel thread {name}")));
            if let Err(e) = result {
                first_error.get_or_insert(e);
            }
        }
        first_error.map_or(Ok(()), Err)
    });
    tracing::info!(
        out = counts.out.load(Ordering::Relaxed),
        inward = counts.inward.load(Ordering::Relaxed),
        refused = counts.refused.load(Ordering::Relaxed),
        "tunnel down"
    );
    // Give the last puts a moment on the wire before the links close.
    std::thread::sleep(std::time::Duration::from_millis(200));
    if let Err(e) = session.close().wait() {
        tracing::debug!(error = %e, "closing the Zenoh session");
    }
    result
}
