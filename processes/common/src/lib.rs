//! What every process binary (simulator, learner, planner, bridge, launcher) sets up the
//! same way, so their logs look alike and obey the same switches, and the line journals
//! they keep in the run directory.

#![warn(missing_docs)]

pub mod journal;

/// Logs to stderr at `info` (`warn` when `quiet`), overridden by `RUST_LOG`; colour only
/// on a terminal; no module paths (the launcher already names the process in each log).
pub fn init_logging(quiet: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(if quiet { "warn" } else { "info" })
    });
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .try_init();
}
