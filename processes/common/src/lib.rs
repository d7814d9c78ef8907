//! The skeleton every process binary (simulator, learner, planner, bridge, launcher)
//! shares, so they take the same flags, log alike and load their configs alike:
//!
//! - [`CommonArgs`]: the flags of every serving process, for `#[command(flatten)]`:
//!   `--config FILE`, `--run-dir DIR`, `-q/--quiet`, `--log-level LEVEL`.
//! - [`init_logging`]: the log set-up those flags choose.
//! - [`config`]: defaults ← TOML file ← flags, with errors naming the file and the key.
//! - [`exit_code`]: the exit status convention (below).
//! - [`journal`]: the line journals the processes keep in the run directory.
//!
//! # Exit status
//!
//! | code | meaning |
//! |------|---------|
//! | [`EXIT_DONE`] (0) | done: the work finished, or `--help` / `--print-config` printed |
//! | [`EXIT_RUNTIME`] (1) | a runtime error (bus, I/O, a peer, a failed episode) |
//! | [`EXIT_BAD_USAGE`] (2) | bad usage or config: clap's usage errors, an unreadable, unparsable or invalid config file or flag value ([`config::ConfigError`]), or a [`usage_error`] |
//!
//! A binary gets this by ending `main` in [`exit_code`]:
//!
//! ```no_run
//! fn main() -> std::process::ExitCode {
//!     tasklevel_process::exit_code(run())
//! }
//! # fn run() -> anyhow::Result<()> { Ok(()) }
//! ```
//!
//! The launcher reads a child's exit status only to tell "finished" (0) from "failed"
//! (anything else), so code 2 changes nothing there.

#![warn(missing_docs)]

pub mod config;
pub use config::ProcessConfig;
pub mod journal;

use std::path::PathBuf;
use std::process::ExitCode;

/// Exit status: done.
pub const EXIT_DONE: u8 = 0;
/// Exit status: a runtime error.
pub const EXIT_RUNTIME: u8 = 1;
/// Exit status: bad usage or config (what clap uses for usage errors as well).
pub const EXIT_BAD_USAGE: u8 = 2;

/// How much a process logs (`--log-level`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogLevel {
    /// Errors only.
    Error,
    /// Warnings and errors (what `--quiet` chooses).
    Warn,
    /// Progress: one line per episode, plan, model (the default).
    Info,
    /// Every message and model update.
    Debug,
    /// Everything, including the bus's and libraries' details.
    Trace,
}

impl LogLevel {
    /// The level's name as `RUST_LOG` spells it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Error => "error",
            Self::Warn => "warn",
            Self::Info => "info",
            Self::Debug => "debug",
            Self::Trace => "trace",
        }
    }

    /// The level chosen by `--log-level` and `--quiet`: `--log-level` if given, else
    /// `warn` when quiet, else `info`. (`RUST_LOG`, when set, overrides both; see
    /// [`init_logging`].)
    pub fn chosen(quiet: bool, level: Option<LogLevel>) -> LogLevel {
        level.unwrap_or(if quiet { Self::Warn } else { Self::Info })
    }
}

/// The flags every serving process has, for `#[command(flatten)]`. A process that
/// explains a flag in its own words changes the help with
/// `#[command(mut_arg("run_dir", |a| a.help("...")))]` on its `Cli`.
#[derive(Debug, Clone, Default, PartialEq, Eq, clap::Args)]
pub struct CommonArgs {
    /// TOML config file; keys it lacks keep their defaults, an unknown key is refused
    /// (`--print-config` shows every key).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Run directory (the launcher gives it): what the process keeps across restarts
    /// lives there.
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Only warnings and errors (same as `--log-level warn`).
    #[arg(long, short)]
    pub quiet: bool,
    /// Log level: error, warn, info (default), debug or trace; overrides --quiet.
    /// `RUST_LOG`, when set, overrides both.
    #[arg(long, value_name = "LEVEL", value_enum, hide_possible_values = true)]
    pub log_level: Option<LogLevel>,
}

impl CommonArgs {
    /// The log level these flags choose (see [`LogLevel::chosen`]).
    pub fn log_level(&self) -> LogLevel {
        LogLevel::chosen(self.quiet, self.log_level)
    }
}

/// Logs to stderr at the level `args` chooses (`info`; `warn` with `--quiet`; or
/// `--log-level`), overridden by `RUST_LOG`; colour only on a terminal; no module paths
/// (the launcher already names the process in each log). A second call does nothing.
pub fn init_logging(args: &CommonArgs) {
    init_logging_at(args.log_level());
}

/// [`init_logging`] for a binary without [`CommonArgs`] (the launcher): `quiet` and an
/// optional `--log-level`.
pub fn init_logging_with(quiet: bool, level: Option<LogLevel>) {
    init_logging_at(LogLevel::chosen(quiet, level));
}

fn init_logging_at(level: LogLevel) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level.as_str()));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .try_init();
}

/// A usage error found after parsing (flags that do not go together, a value out of
/// range): exits with [`EXIT_BAD_USAGE`] through [`exit_code`].
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// A [`UsageError`] as an `anyhow::Error`, for `return Err(usage_error(...))`.
pub fn usage_error(message: impl Into<String>) -> anyhow::Error {
    UsageError(message.into()).into()
}

/// The exit status of an error: [`EXIT_BAD_USAGE`] when it is (or was caused by) a
/// [`config::ConfigError`] or a [`UsageError`], else [`EXIT_RUNTIME`].
pub fn error_exit_code(error: &anyhow::Error) -> u8 {
    let bad_usage = error
        .chain()
        .any(|e| e.is::<config::ConfigError>() || e.is::<UsageError>());
    if bad_usage {
        EXIT_BAD_USAGE
    } else {
        EXIT_RUNTIME
    }
}

/// Ends `main`: `Ok` exits 0; an error is printed to stderr as `Error: …` with its
/// causes (as a `main` returning `Result` prints it) and exits with
/// [`error_exit_code`].
pub fn exit_code(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::from(EXIT_DONE),
        Err(e) => {
            eprintln!("Error: {e:?}");
            ExitCode::from(error_exit_code(&e))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        common: CommonArgs,
        #[arg(long)]
        own: Option<u32>,
    }

    fn parse(args: &[&str]) -> Result<CommonArgs, clap::Error> {
        Cli::try_parse_from(std::iter::once("p").chain(args.iter().copied())).map(|c| c.common)
    }

    #[test]
    fn the_common_flags_parse() {
        let c = parse(&["--config", "c.toml", "--run-dir", "r", "--own", "1"]).expect("parse");
        assert_eq!(c.config, Some(PathBuf::from("c.toml")));
        assert_eq!(c.run_dir, Some(PathBuf::from("r")));
        assert!(!c.quiet && c.log_level.is_none());
        assert_eq!(c.log_level(), LogLevel::Info);
        assert_eq!(parse(&[]).expect("bare"), CommonArgs::default());
    }

    #[test]
    fn quiet_and_log_level() {
        for q in ["-q", "--quiet"] {
            let c = parse(&[q]).expect("quiet");
            assert!(c.quiet);
            assert_eq!(c.log_level(), LogLevel::Warn, "{q} means warn");
        }
        let c = parse(&["--log-level", "debug"]).expect("level");
        assert_eq!(c.log_level, Some(LogLevel::Debug));
        assert_eq!(c.log_level(), LogLevel::Debug);
        let c = parse(&["-q", "--log-level", "trace"]).expect("both");
        assert_eq!(
            c.log_level(),
            LogLevel::Trace,
            "--log-level overrides --quiet"
        );
        for (name, level) in [
            ("error", LogLevel::Error),
            ("warn", LogLevel::Warn),
            ("info", LogLevel::Info),
            ("debug", LogLevel::Debug),
            ("trace", LogLevel::Trace),
        ] {
            let c = parse(&["--log-level", name]).expect(name);
            assert_eq!(c.log_level, Some(level));
            assert_eq!(level.as_str(), name);
        }
        let e = parse(&["--log-level", "loud"]).expect_err("unknown level");
        assert_eq!(e.exit_code(), i32::from(EXIT_BAD_USAGE), "clap exits 2");
        assert!(parse(&["--log-level"]).is_err(), "needs a value");
        assert_eq!(LogLevel::chosen(false, None), LogLevel::Info);
        assert_eq!(LogLevel::chosen(true, None), LogLevel::Warn);
    }

    #[test]
    fn config_and_usage_errors_exit_2_others_1() {
        let bad = config::from_toml::<u8>("x", std::path::Path::new("f.toml"))
            .map(drop)
            .context("loading the planner's config");
        let bad = bad.expect_err("not a config");
        assert_eq!(error_exit_code(&bad), EXIT_BAD_USAGE, "found under context");
        let e = usage_error("--record works in --standalone mode only");
        assert_eq!(error_exit_code(&e), EXIT_BAD_USAGE);
        let e = anyhow::anyhow!("joining the bus");
        assert_eq!(error_exit_code(&e), EXIT_RUNTIME);
        let e = anyhow::Error::new(std::io::Error::other("disk full"));
        assert_eq!(error_exit_code(&e), EXIT_RUNTIME);
    }
}
