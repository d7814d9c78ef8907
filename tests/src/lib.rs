//! System-test harness: finds the real binaries, gives every test its own bus prefix
//! and scratch directory, captures each child's output line by line, kills children on
//! drop, removes the test's bus files, and enforces a deadline per test.

use anyhow::{Context, Result, anyhow, bail};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Directory of the binaries of the build that compiled this test (target/<profile>).
pub fn bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("current_exe")?;
    let mut dir = exe
        .parent()
        .context("test binary has no directory")?
        .to_path_buf();
    if dir.ends_with("deps") {
        dir.pop();
    }
    Ok(dir)
}

fn newest_source(dir: &Path) -> Option<std::time::SystemTime> {
    let mut newest = None;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).ok()?.flatten() {
            let path = entry.path();
            if path.is_dir() {
                // Integration tests, benches and examples are not linked into a binary:
                // editing one leaves the binary as it is (cargo does not rebuild it).
                let linked = !path.file_name().is_some_and(|n| {
                    ["tests", "benches", "examples", "target"].contains(&n.to_str().unwrap_or(""))
                });
                if linked {
                    stack.push(path);
                }
            } else if (path.extension().is_some_and(|e| e == "rs")
                || path.file_name().is_some_and(|n| n == "Cargo.toml"))
                && let Ok(t) = entry.metadata().and_then(|m| m.modified())
            {
                newest = Some(newest.map_or(t, |n: std::time::SystemTime| n.max(t)));
            }
        }
    }
    newest
}

/// Crate directory of a workspace binary, for the staleness check.
fn crate_dir(name: &str) -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent()?;
    let rel = match name {
        "simulator" | "learner" | "planner" | "bridge" => format!("processes/{name}"),
        "launcher" => "launch".to_string(),
        "bus-probe" => "tests".to_string(),
        _ => return None,
    };
    Some(root.join(rel))
}

/// Directories besides its own crate whose sources a binary is built from (its
/// workspace dependencies; a change elsewhere does not rebuild it).
fn linked_dirs(name: &str) -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let shared: &[&str] = match name {
        "learner" => &["msgs", "bus", "models", "task"],
        "planner" => &["msgs", "bus", "models", "ddp", "task"],
        "simulator" | "bridge" => &["msgs", "bus", "task", "episode"],
        "bus-probe" => &["msgs", "bus", "task"],
        _ => &["."],
    };
    let mut dirs: Vec<PathBuf> = shared.iter().map(|d| root.join("shared").join(d)).collect();
    if name == "launcher" {
        // It links the process crates whose configs it checks.
        for p in ["simulator", "learner", "planner"] {
            dirs.push(root.join("processes").join(p));
        }
    }
    dirs
}

/// Path of the workspace binary `name`, built by the same `cargo test --workspace`
/// invocation (cargo builds the binaries of every package before running any test; a
/// nested `cargo build` would wait forever on the build lock). Refuses a binary older
/// than its crate's sources, which `cargo test -p tasklevel-system-tests` alone would
/// leave behind.
pub fn bin_path(name: &str) -> Result<PathBuf> {
    let path = bin_dir()?.join(name);
    if !path.is_file() {
        bail!(
            "binary {name} not found at {}: run the README test command \
             (`cargo test --release --workspace`) or `cargo build --release --workspace --bins`",
            path.display()
        );
    }
    if let (Some(dir), Ok(built)) = (crate_dir(name), path.metadata().and_then(|m| m.modified()))
        && std::iter::once(&dir)
            .chain(&linked_dirs(name))
            .filter_map(|d| newest_source(d))
            .any(|src| src > built)
    {
        bail!(
            "binary {} is older than the sources in {}: run the README test command \
             (`cargo test --release --workspace`) or `cargo build --release --workspace --bins`",
            path.display(),
            dir.display()
        );
    }
    Ok(path)
}

/// A line a child printed, with when the harness read it.
#[derive(Debug, Clone)]
pub struct Line {
    pub at: Instant,
    pub text: String,
    /// True for stderr.
    pub stderr: bool,
}

/// A running child process; killed on drop.
#[derive(Debug)]
pub struct Proc {
    pub name: String,
    child: Child,
    lines: Receiver<Line>,
    seen: Vec<Line>,
    deadline: Instant,
}

impl Proc {
    /// OS process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits (until the test deadline at most) for a stdout line that `pred` accepts;
    /// returns it. Lines read meanwhile are kept in [`Proc::output`].
    pub fn expect_line(&mut self, timeout: Duration, pred: impl Fn(&str) -> bool) -> Result<Line> {
        if let Some(l) = self.seen.iter().find(|l| !l.stderr && pred(&l.text)) {
            return Ok(l.clone());
        }
        let until = (Instant::now() + timeout).min(self.deadline);
        loop {
            let left = until.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    let hit = !line.stderr && pred(&line.text);
                    self.seen.push(line.clone());
                    if hit {
                        return Ok(line);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {
                    bail!(
                        "{}: no matching line within {:?}; output so far:\n{}",
                        self.name,
                        timeout,
                        self.output()
                    )
                }
                Err(RecvTimeoutError::Disconnected) => {
                    bail!(
                        "{}: exited without a matching line; output:\n{}",
                        self.name,
                        self.output()
                    )
                }
            }
        }
    }

    /// Everything read so far (stdout and stderr, in arrival order).
    pub fn output(&self) -> String {
        self.seen
            .iter()
            .map(|l| format!("{}{}\n", if l.stderr { "[err] " } else { "" }, l.text))
            .collect()
    }

    /// Waits for the process to exit (until the test deadline at most), collecting its
    /// remaining output. Returns the exit status.
    pub fn wait_exit(&mut self, timeout: Duration) -> Result<std::process::ExitStatus> {
        let until = (Instant::now() + timeout).min(self.deadline);
        loop {
            while let Ok(line) = self.lines.try_recv() {
                self.seen.push(line);
            }
            if let Some(status) = self.child.try_wait()? {
                // Let the reader threads hand over the last lines.
                let grace = Instant::now() + Duration::from_millis(500);
                while let Ok(line) = self
                    .lines
                    .recv_timeout(grace.saturating_duration_since(Instant::now()))
                {
                    self.seen.push(line);
                }
                return Ok(status);
            }
            if Instant::now() >= until {
                bail!(
                    "{}: still running after {:?}; output so far:\n{}",
                    self.name,
                    timeout,
                    self.output()
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// SIGKILL, and reap.
    pub fn kill(&mut self) -> Result<Instant> {
        self.child.kill().context("kill")?;
        let at = Instant::now();
        let _ = self.child.wait();
        Ok(at)
    }

    /// SIGTERM (the clean-stop request).
    pub fn terminate(&self) -> Result<()> {
        let status = Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status()
            .context("running kill -TERM")?;
        if !status.success() {
            bail!("kill -TERM {} failed", self.child.id());
        }
        Ok(())
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// One system test's environment.
#[derive(Debug)]
pub struct Harness {
    pub name: String,
    pub prefix: String,
    pub dir: PathBuf,
    deadline: Instant,
    done: Arc<AtomicBool>,
    pids: Arc<Mutex<Vec<u32>>>,
}

impl Harness {
    /// A fresh prefix and scratch directory; the test must end within `deadline`, or the
    /// watchdog kills its children and aborts the test binary with a message.
    pub fn new(name: &str, deadline: Duration) -> Result<Self> {
        let prefix = tasklevel_bus::unique_prefix(name);
        let dir = std::env::temp_dir().join(format!("tasklevel-test-{prefix}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let done = Arc::new(AtomicBool::new(false));
        let pids: Arc<Mutex<Vec<u32>>> = Arc::new(Mutex::new(Vec::new()));
        {
            let done = done.clone();
            let pids = pids.clone();
            let name = name.to_string();
            let prefix = prefix.clone();
            std::thread::spawn(move || {
                let end = Instant::now() + deadline;
                while Instant::now() < end {
                    if done.load(Ordering::Relaxed) {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
                if done.load(Ordering::Relaxed) {
                    return;
                }
                eprintln!("system test {name} exceeded its deadline of {deadline:?}: aborting");
                if let Ok(pids) = pids.lock() {
                    for pid in pids.iter() {
                        let _ = Command::new("kill")
                            .arg("-KILL")
                            .arg(pid.to_string())
                            .status();
                    }
                }
                let _ = tasklevel_bus::remove_bus_files(&prefix);
                std::process::abort();
            });
        }
        Ok(Self {
            name: name.to_string(),
            prefix,
            dir,
            deadline: Instant::now() + deadline,
            done,
            pids,
        })
    }

    /// Time left before the deadline.
    pub fn left(&self) -> Duration {
        self.deadline.saturating_duration_since(Instant::now())
    }

    /// Starts workspace binary `bin` with `args`, on this test's bus.
    pub fn spawn(&self, bin: &str, args: &[&str]) -> Result<Proc> {
        self.spawn_path(&bin_path(bin)?, bin, args)
    }

    /// Starts the program at `path`.
    pub fn spawn_path(&self, path: &Path, label: &str, args: &[&str]) -> Result<Proc> {
        let mut child = Command::new(path)
            .args(args)
            .env(tasklevel_bus::PREFIX_ENV, &self.prefix)
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
            )
            .env("NO_COLOR", "1")
            .current_dir(&self.dir)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", path.display()))?;
        if let Ok(mut pids) = self.pids.lock() {
            pids.push(child.id());
        }
        let (tx, rx) = channel();
        let out = child.stdout.take().ok_or_else(|| anyhow!("no stdout"))?;
        let err = child.stderr.take().ok_or_else(|| anyhow!("no stderr"))?;
        let tx2 = tx.clone();
        std::thread::spawn(move || {
            for text in BufReader::new(out).lines().map_while(|l| l.ok()) {
                if tx
                    .send(Line {
                        at: Instant::now(),
                        text,
                        stderr: false,
                    })
                    .is_err()
                {
                    break;
                }
            }
        });
        std::thread::spawn(move || {
            for text in BufReader::new(err).lines().map_while(|l| l.ok()) {
                if tx2
                    .send(Line {
                        at: Instant::now(),
                        text,
                        stderr: true,
                    })
                    .is_err()
                {
                    break;
                }
            }
        });
        Ok(Proc {
            name: label.to_string(),
            child,
            lines: rx,
            seen: Vec::new(),
            deadline: self.deadline,
        })
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
        let _ = tasklevel_bus::remove_bus_files(&self.prefix);
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Parses `key=value` pairs of a summary line such as `summary accepted=5 rejected=0`.
pub fn fields(line: &str) -> std::collections::BTreeMap<String, String> {
    line.split_whitespace()
        .filter_map(|kv| kv.split_once('='))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// The numeric field `key` of a summary line.
pub fn field_u64(line: &str, key: &str) -> Result<u64> {
    fields(line)
        .get(key)
        .ok_or_else(|| anyhow!("no {key}= in {line:?}"))?
        .parse()
        .with_context(|| format!("{key} in {line:?}"))
}

/// Samples per stage from the table `learner --replay` prints (rows `stage name samples …`
/// after the `stage name samples` header).
pub fn replay_sample_counts(out: &str) -> Result<Vec<u64>> {
    let mut lines = out.lines().skip_while(|l| !l.starts_with("stage name"));
    if lines.next().is_none() {
        bail!("no table in the replay output:\n{out}");
    }
    let mut counts = Vec::new();
    for l in lines.take_while(|l| !l.trim().is_empty()) {
        let cols: Vec<&str> = l.split_whitespace().collect();
        let n = cols
            .get(2)
            .ok_or_else(|| anyhow!("short replay row {l:?}"))?
            .parse()
            .with_context(|| format!("samples in {l:?}"))?;
        counts.push(n);
    }
    Ok(counts)
}

/// Columns of episodes.csv that depend on timing or crashes, not on the seed.
pub use tasklevel_launch::results::NOT_SEED_COLUMNS;

/// A CSV file read by its header.
#[derive(Debug)]
pub struct Csv {
    pub header: Vec<String>,
    pub rows: Vec<std::collections::BTreeMap<String, String>>,
}

/// Reads a CSV file with a header line.
pub fn read_csv(path: &Path) -> Result<Csv> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .context("empty csv")?
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect()
        })
        .collect();
    Ok(Csv { header, rows })
}

/// Column `key` of `row` as a number.
pub fn num(row: &std::collections::BTreeMap<String, String>, key: &str) -> Result<f64> {
    row.get(key)
        .with_context(|| format!("no column {key}"))?
        .parse()
        .with_context(|| format!("column {key}"))
}

/// Starts the launcher on `file` into `run_dir` (quiet).
pub fn spawn_launcher(h: &Harness, file: &Path, run_dir: &Path) -> Result<Proc> {
    h.spawn_path(
        &bin_path("launcher")?,
        "launcher",
        &[
            &file.to_string_lossy(),
            "--run-dir",
            &run_dir.to_string_lossy(),
            "--quiet",
        ],
    )
}

/// Runs the launcher on `file` into `run_dir` and waits for it to succeed.
pub fn run_launcher(h: &Harness, file: &Path, run_dir: &Path) -> Result<Proc> {
    let mut p = spawn_launcher(h, file, run_dir)?;
    let status = p.wait_exit(h.left().saturating_sub(Duration::from_secs(5)))?;
    if !status.success() {
        bail!("launcher failed ({status}):\n{}", p.output());
    }
    Ok(p)
}

/// Replays a run's transition log with `learner --replay` (output under `h.dir/out`) and
/// returns the samples per stage it holds.
pub fn replay_counts(h: &Harness, run_dir: &Path, out: &str) -> Result<Vec<u64>> {
    let replay = Command::new(bin_path("learner")?)
        .arg("--replay")
        .arg(run_dir)
        .arg("--out")
        .arg(h.dir.join(out))
        .output()?;
    let text = String::from_utf8_lossy(&replay.stdout).into_owned();
    if !replay.status.success() {
        bail!(
            "replay failed: {text}\n{}",
            String::from_utf8_lossy(&replay.stderr)
        );
    }
    replay_sample_counts(&text)
}

/// Checks that two episodes.csv files hold the same episodes in every column but the
/// timing and restart ones; `what` names the two in the message.
pub fn assert_same_episodes(a: &Csv, b: &Csv, what: &str) {
    assert_eq!(a.header, b.header, "{what}: other columns");
    assert_eq!(a.rows.len(), b.rows.len(), "{what}: other episode counts");
    for (e, (ra, rb)) in a.rows.iter().zip(&b.rows).enumerate() {
        for col in a
            .header
            .iter()
            .filter(|c| !NOT_SEED_COLUMNS.contains(&c.as_str()))
        {
            assert_eq!(ra[col], rb[col], "episode {e} column {col}: {what}");
        }
    }
}
