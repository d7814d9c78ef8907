//! Child processes: start with the run's prefix and config, prefix and collect their
//! output, notice exits, restart, and stop them (SIGTERM, then SIGKILL).

use anyhow::{Context, Result};
use indicatif::ProgressBar;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Prints a line above the progress bar, or plainly to stderr when the bar is hidden
/// (not a terminal: indicatif then drops `println`).
pub fn say(bar: &ProgressBar, line: impl AsRef<str>) {
    if bar.is_hidden() {
        eprintln!("{}", line.as_ref());
    } else {
        bar.println(line);
    }
}

/// How a child ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Exit {
    /// Exit status 0.
    Clean(String),
    /// Non-zero status or a signal: name, a description, how long it had run.
    Failed(String, String, Duration),
}

#[derive(Debug)]
struct Running {
    child: Child,
    started: Instant,
}

/// The restart log in the run directory.
pub const RESTARTS_FILE: &str = "restarts.csv";

/// First wait before restarting a process that died.
const FIRST_BACKOFF: Duration = Duration::from_millis(100);
/// Longest wait before a restart.
const MAX_BACKOFF: Duration = Duration::from_secs(5);
/// A process that dies sooner than this after its start doubles its next wait.
const QUICK_DEATH: Duration = Duration::from_secs(5);

/// The run's children.
#[derive(Debug)]
pub struct Supervisor {
    bin_dir: PathBuf,
    run_dir: PathBuf,
    prefix: String,
    bar: ProgressBar,
    quiet: bool,
    children: BTreeMap<String, Running>,
    starts: BTreeMap<String, u32>,
    /// Per process: the wait before its next restart.
    backoff: BTreeMap<String, Duration>,
    /// Per process: arguments it gets at every start (before a start's own).
    args: BTreeMap<String, Vec<String>>,
}

impl Supervisor {
    pub fn new(
        bin_dir: &Path,
        run_dir: &Path,
        prefix: &str,
        bar: ProgressBar,
        quiet: bool,
    ) -> Self {
        Self {
            bin_dir: bin_dir.to_path_buf(),
            run_dir: run_dir.to_path_buf(),
            prefix: prefix.to_string(),
            bar,
            quiet,
            children: BTreeMap::new(),
            starts: BTreeMap::new(),
            backoff: BTreeMap::new(),
            args: BTreeMap::new(),
        }
    }

    /// Arguments `name` gets at every start and restart.
    pub fn set_args(&mut self, name: &str, args: Vec<String>) {
        self.args.insert(name.to_string(), args);
    }

    /// Times `name` has been restarted.
    pub fn restarts(&self, name: &str) -> u32 {
        self.starts.get(name).map_or(0, |s| s.saturating_sub(1))
    }

    /// Restarts of every process, by name.
    pub fn all_restarts(&self) -> BTreeMap<String, u32> {
        self.starts
            .keys()
            .map(|n| (n.clone(), self.restarts(n)))
            .collect()
    }

    /// Restarts of all processes together.
    pub fn total_restarts(&self) -> u32 {
        self.starts.keys().map(|n| self.restarts(n)).sum()
    }

    /// Whether `name` is running.
    pub fn is_running(&self, name: &str) -> bool {
        self.children.contains_key(name)
    }

    /// When the running `name` was started (`None`: it is not running).
    pub fn started_at(&self, name: &str) -> Option<Instant> {
        self.children.get(name).map(|r| r.started)
    }

    /// How long the most recently (re)started running child has run (`None`: none runs).
    pub fn youngest_age(&self) -> Option<Duration> {
        self.children.values().map(|r| r.started.elapsed()).min()
    }

    /// SIGKILLs `name` (its exit is then seen by [`poll_exits`](Self::poll_exits));
    /// the pid it had, or `None` when it was not running.
    pub fn kill(&mut self, name: &str) -> Option<u32> {
        let r = self.children.get_mut(name)?;
        // One that has exited already (its exit not yet polled) is not killed: its clean
        // exit must not count as a kill.
        if !matches!(r.child.try_wait(), Ok(None)) {
            return None;
        }
        let pid = r.child.id();
        r.child.kill().ok().map(|_| pid)
    }

    /// How long to wait before restarting `name`, which failed (`why`) after running for
    /// `lived`: doubling from 0.1 s while it keeps dying within 5 s of its start, at most
    /// 5 s; back to 0.1 s after a longer life. Each failure is a line of
    /// `<run>/restarts.csv`.
    pub fn restart_delay(&mut self, name: &str, why: &str, lived: Duration) -> Duration {
        let b = self
            .backoff
            .entry(name.to_string())
            .or_insert(FIRST_BACKOFF);
        if lived >= QUICK_DEATH {
            *b = FIRST_BACKOFF;
        }
        let delay = *b;
        *b = (delay * 2).min(MAX_BACKOFF);
        let path = self.run_dir.join(RESTARTS_FILE);
        let line = format!(
            "{:.3},{name},{},{:.3},{:.3}\n",
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64()),
            why.replace(',', ";"),
            lived.as_secs_f64(),
            delay.as_secs_f64()
        );
        let written = (|| -> std::io::Result<()> {
            let new = !path.exists();
            let mut f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)?;
            if new {
                f.write_all(b"unix_time_s,process,why,lived_s,delay_s\n")?;
            }
            f.write_all(line.as_bytes())
        })();
        if let Err(e) = written {
            tracing::warn!(file = %path.display(), error = %e, "restart not logged");
        }
        delay
    }

    /// Starts (or restarts) `name` (the binary of its [kind](crate::config::process_kind))
    /// with `--config <run>/<name>.toml --run-dir <run>`, its [set](Self::set_args)
    /// arguments and `extra` arguments.
    pub fn start(&mut self, name: &str, extra: &[&str]) -> Result<()> {
        let bin = self.bin_dir.join(crate::config::process_kind(name));
        if !bin.is_file() {
            anyhow::bail!(
                "binary {} not found; build with `cargo build --release --workspace --bins`",
                bin.display()
            );
        }
        let config = self.run_dir.join(format!("{name}.toml"));
        let mut child = Command::new(&bin)
            .arg("--config")
            .arg(&config)
            .arg("--run-dir")
            .arg(&self.run_dir)
            .args(self.args.get(name).into_iter().flatten())
            .args(extra)
            .env(tasklevel_bus::PREFIX_ENV, &self.prefix)
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        // The first start is not a restart: count starts and subtract one.
        let starts = self.starts.entry(name.to_string()).or_insert(0);
        *starts += 1;
        let restarts = *starts - 1;
        let log_path = self.run_dir.join("logs").join(format!("{name}.log"));
        let log = Arc::new(Mutex::new(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&log_path)
                .with_context(|| format!("opening {}", log_path.display()))?,
        ));
        for stream in [
            child
                .stdout
                .take()
                .map(|s| Box::new(s) as Box<dyn std::io::Read + Send>),
            child
                .stderr
                .take()
                .map(|s| Box::new(s) as Box<dyn std::io::Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let log = log.clone();
            let bar = self.bar.clone();
            let quiet = self.quiet;
            let label = name.to_string();
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(|l| l.ok()) {
                    if let Ok(mut f) = log.lock() {
                        let _ = writeln!(f, "{line}");
                    }
                    if !quiet {
                        say(&bar, format!("[{label}] {line}"));
                    }
                }
            });
        }
        tracing::debug!(process = name, pid = child.id(), restarts, "started");
        self.children.insert(
            name.to_string(),
            Running {
                child,
                started: Instant::now(),
            },
        );
        Ok(())
    }

    /// Children that exited since the last call (they are forgotten).
    pub fn poll_exits(&mut self) -> Result<Vec<Exit>> {
        let mut exits = Vec::new();
        let mut gone = Vec::new();
        for (name, r) in self.children.iter_mut() {
            if let Some(status) = r.child.try_wait()? {
                gone.push(name.clone());
                if status.success() {
                    exits.push(Exit::Clean(name.clone()));
                } else {
                    exits.push(Exit::Failed(
                        name.clone(),
                        status.to_string(),
                        r.started.elapsed(),
                    ));
                }
            }
        }
        for name in gone {
            self.children.remove(&name);
        }
        Ok(exits)
    }

    /// SIGTERM every child, wait up to `grace` for all, then SIGKILL the rest.
    pub fn stop_all(&mut self, grace: Duration) {
        for (name, r) in &self.children {
            let status = Command::new("kill")
                .arg("-TERM")
                .arg(r.child.id().to_string())
                .status();
            if !status.is_ok_and(|s| s.success()) {
                tracing::debug!(process = %name, "SIGTERM not delivered (already gone?)");
            }
        }
        let until = Instant::now() + grace;
        while Instant::now() < until && !self.children.is_empty() {
            self.children
                .retain(|_, r| matches!(r.child.try_wait(), Ok(None)));
            std::thread::sleep(Duration::from_millis(50));
        }
        for (name, r) in self.children.iter_mut() {
            tracing::warn!(process = %name, "did not stop after SIGTERM; killing");
            let _ = r.child.kill();
            let _ = r.child.wait();
        }
        self.children.clear();
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        for r in self.children.values_mut() {
            let _ = r.child.kill();
            let _ = r.child.wait();
        }
    }
}
