//! Runs a study's (config, seed) runs as child launchers, K at a time, each in its own
//! process group; shows progress; stops them all cleanly on SIGINT/SIGTERM.

use super::metrics::run_metrics_last;
use super::table::CsvTable;
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};
use tasklevel_bus::{Bus, BusError};

/// How long a child launcher gets to stop its processes after SIGTERM before its whole
/// process group is killed (it gives its own processes 10 s).
const STOP_GRACE: Duration = Duration::from_secs(20);
/// How often children and progress are looked at.
const TICK: Duration = Duration::from_millis(250);

/// One run of the study.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    /// Config name.
    pub config: String,
    /// Seed of the run (`--seed` of the child launcher).
    pub seed: u64,
    /// The config's generated launch file.
    pub launch_file: PathBuf,
    /// Run directory (`--run-dir`); launcher.log goes there too.
    pub run_dir: PathBuf,
    /// Episodes to run (`--episodes`).
    pub episodes: u64,
    /// Episodes the "last" metrics average over.
    pub last: usize,
}

impl RunSpec {
    /// `<config>-seed<seed>`: the run's name and directory name.
    pub fn name(&self) -> String {
        run_name(&self.config, self.seed)
    }

    /// The child launcher's own output.
    pub fn log_path(&self) -> PathBuf {
        self.run_dir.join("launcher.log")
    }

    fn episodes_csv(&self) -> PathBuf {
        self.run_dir.join("episodes.csv")
    }
}

/// The name of the run of `config` with `seed`.
pub fn run_name(config: &str, seed: u64) -> String {
    format!("{config}-seed{seed}")
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum RunStatus {
    /// The launcher exited successfully: every episode is in episodes.csv.
    Completed,
    /// The launcher exited with an error (the description says how).
    Failed(String),
    /// Stopped by an interrupt of the study.
    Interrupted,
    /// Not started: the study was interrupted first.
    NotStarted,
}

/// A run after the study.
#[derive(Debug, Clone, PartialEq)]
pub struct RunResult {
    /// The run.
    pub spec: RunSpec,
    /// How it ended.
    pub status: RunStatus,
    /// Wall time from its start to its end (zero when not started).
    pub wall: Duration,
}

struct Running {
    index: usize,
    child: Child,
    started: Instant,
}

/// Episodes a run has written so far (lines of its episodes.csv after the header).
fn episodes_written(path: &Path) -> u64 {
    std::fs::read(path).map_or(0, |b| {
        (b.iter().filter(|&&c| c == b'\n').count() as u64).saturating_sub(1)
    })
}

fn start(exe: &Path, spec: &RunSpec) -> Result<Child> {
    std::fs::create_dir_all(&spec.run_dir)
        .with_context(|| format!("creating {}", spec.run_dir.display()))?;
    let log = std::fs::File::create(spec.log_path())
        .with_context(|| format!("creating {}", spec.log_path().display()))?;
    Command::new(exe)
        .arg(&spec.launch_file)
        .arg("--seed")
        .arg(spec.seed.to_string())
        .arg("--episodes")
        .arg(spec.episodes.to_string())
        .arg("--run-dir")
        .arg(&spec.run_dir)
        .arg("--quiet")
        .env("NO_COLOR", "1")
        // Its own process group: a Ctrl-C on the terminal reaches the study only, which
        // stops each run through its launcher.
        .process_group(0)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))
}

fn signal(target: &str, sig: &str) -> bool {
    Command::new("kill")
        .args([sig, "--", target])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// SIGTERM every launcher; after STOP_GRACE, SIGKILL the process group of any left.
fn stop_all(running: &mut Vec<Running>) {
    for r in running.iter() {
        signal(&r.child.id().to_string(), "-TERM");
    }
    let until = Instant::now() + STOP_GRACE;
    while Instant::now() < until && !running.is_empty() {
        running.retain_mut(|r| matches!(r.child.try_wait(), Ok(None)));
        std::thread::sleep(Duration::from_millis(50));
    }
    for r in running.iter_mut() {
        // Not reaped yet, so the group id is still this child's.
        tracing::warn!(
            pid = r.child.id(),
            "run did not stop after SIGTERM; killing its process group"
        );
        signal(&format!("-{}", r.child.id()), "-KILL");
        let _ = r.child.wait();
    }
    running.clear();
}

fn describe(status: ExitStatus) -> RunStatus {
    if status.success() {
        RunStatus::Completed
    } else {
        RunStatus::Failed(status.to_string())
    }
}

/// Progress display: a bar on a terminal, otherwise one log line per finished run.
struct Progress {
    bar: ProgressBar,
}

impl Progress {
    fn new(total_episodes: u64, show_bar: bool) -> Self {
        let bar = if show_bar {
            let b = ProgressBar::new(total_episodes);
            b.set_style(
                ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} episodes  {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            b
        } else {
            ProgressBar::hidden()
        };
        Self { bar }
    }

    fn update(&self, specs: &[RunSpec], done: &[RunResult], running: &[Running]) {
        if self.bar.is_hidden() {
            return;
        }
        let finished: u64 = done
            .iter()
            .map(|r| episodes_written(&r.spec.episodes_csv()))
            .sum();
        let now: Vec<(String, u64)> = running
            .iter()
            .map(|r| {
                let s = &specs[r.index];
                (s.name(), episodes_written(&s.episodes_csv()))
            })
            .collect();
        self.bar
            .set_position(finished + now.iter().map(|(_, n)| n).sum::<u64>());
        let list: Vec<String> = now
            .iter()
            .map(|(name, n)| format!("{name} {n}/{}", specs[0].episodes))
            .collect();
        self.bar.set_message(format!(
            "runs {}/{} done; {}",
            done.len(),
            specs.len(),
            list.join(", ")
        ));
    }

    fn finished(&self, r: &RunResult) {
        let name = r.spec.name();
        let wall = format!("{:.1}", r.wall.as_secs_f64());
        match &r.status {
            RunStatus::Completed => {
                let metrics = CsvTable::read(&r.spec.episodes_csv())
                    .and_then(|t| t.outcomes())
                    .map(|o| run_metrics_last(&o, r.spec.last));
                let Ok(m) = metrics else {
                    self.say(format!("{name}: completed in {wall} s"));
                    return;
                };
                let (err, spill, ret) = (
                    format!("{:.3}", m.last_error),
                    format!("{:.3}", m.last_spill),
                    format!("{:.2}", m.last_return),
                );
                if self.bar.is_hidden() {
                    tracing::info!(run = %name, wall_s = %wall, last_n = m.last_n, last_error = %err, last_spill = %spill, last_return = %ret, "run completed");
                } else {
                    self.bar.println(format!(
                        "{name}: completed in {wall} s; last {}: |poured − target| {err}, spilled {spill}, return {ret}",
                        m.last_n
                    ));
                }
            }
            RunStatus::Failed(why) => {
                let log = r.spec.log_path();
                if !self.bar.is_hidden() {
                    self.bar
                        .println(format!("{name}: FAILED ({why}); see {}", log.display()));
                }
                tracing::warn!(run = %name, %why, log = %log.display(), "run failed");
            }
            RunStatus::Interrupted | RunStatus::NotStarted => {}
        }
    }

    /// A line above the bar, or a log line without one.
    fn say(&self, line: String) {
        if self.bar.is_hidden() {
            tracing::info!("{line}");
        } else {
            self.bar.println(line);
        }
    }
}

/// Runs every spec, `parallel` at a time, with the launcher binary `exe`. Returns a
/// result per spec (in spec order) and whether the study was interrupted.
pub fn run_all(
    specs: &[RunSpec],
    parallel: usize,
    exe: &Path,
    show_bar: bool,
) -> Result<(Vec<RunResult>, bool)> {
    // The study's own bus node, only to catch SIGINT/SIGTERM the way every process does;
    // the first wait installs the handler before any child exists.
    let prefix = tasklevel_bus::unique_prefix("study");
    let bus = Bus::open(&prefix, "study")?;
    let mut interrupted = matches!(bus.sleep(Duration::ZERO), Err(BusError::Terminated));
    let progress = Progress::new(specs.iter().map(|s| s.episodes).sum(), show_bar);
    let mut results: Vec<Option<RunResult>> = vec![None; specs.len()];
    let mut done: Vec<RunResult> = Vec::new();
    let mut running: Vec<Running> = Vec::new();
    let mut next = 0;
    let outcome = (|| -> Result<()> {
        while !interrupted && (next < specs.len() || !running.is_empty()) {
            while next < specs.len() && running.len() < parallel.max(1) {
                tracing::debug!(run = %specs[next].name(), "starting");
                running.push(Running {
                    index: next,
                    child: start(exe, &specs[next])?,
                    started: Instant::now(),
                });
                next += 1;
            }
            let mut still = Vec::with_capacity(running.len());
            for mut r in running.drain(..) {
                match r.child.try_wait()? {
                    None => still.push(r),
                    Some(status) => {
                        let result = RunResult {
                            spec: specs[r.index].clone(),
                            status: describe(status),
                            wall: r.started.elapsed(),
                        };
                        progress.finished(&result);
                        done.push(result.clone());
                        results[r.index] = Some(result);
                    }
                }
            }
            running = still;
            progress.update(specs, &done, &running);
            if let Err(BusError::Terminated) = bus.sleep(TICK) {
                interrupted = true;
            }
        }
        Ok(())
    })();
    if interrupted || outcome.is_err() {
        if interrupted {
            progress.bar.println("interrupted: stopping every run");
            tracing::warn!(running = running.len(), "interrupted: stopping every run");
        }
        for r in &running {
            results[r.index] = Some(RunResult {
                spec: specs[r.index].clone(),
                status: RunStatus::Interrupted,
                wall: r.started.elapsed(),
            });
        }
        stop_all(&mut running);
    }
    progress.bar.finish_and_clear();
    drop(bus);
    if let Err(e) = tasklevel_bus::remove_bus_files(&prefix) {
        tracing::warn!(error = %e, "could not remove the study's bus files");
    }
    outcome?;
    let results = results
        .into_iter()
        .zip(specs)
        .map(|(r, spec)| {
            r.unwrap_or_else(|| RunResult {
                spec: spec.clone(),
                status: RunStatus::NotStarted,
                wall: Duration::ZERO,
            })
        })
        .collect();
    Ok((results, interrupted))
}
