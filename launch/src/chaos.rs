//! `launcher chaos`: the same run twice with one seed, once undisturbed and once while a
//! seeded schedule SIGKILLs the learner, the planner and the episode source at random
//! moments; then the two are compared. A sound system loses no transition, stores none
//! twice, and in lock-step mode ends with the same episodes.csv (timing and restart
//! columns aside), the same transition log and the same model checkpoints.

use crate::results::NOT_SEED_COLUMNS;
use crate::{RunArgs, run, run_with, supervise, unix_time};
use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use supervise::Supervisor;
use tasklevel_learner::transitions_log;

/// Flags of `launcher chaos`.
#[derive(Debug, Clone, clap::Args)]
pub struct ChaosArgs {
    /// Launch file of both runs (lock-step mode, so the two can be equal).
    #[arg(default_value = "launch/default.toml")]
    pub launch_file: PathBuf,
    /// Episodes of each run.
    #[arg(long, default_value_t = 60)]
    pub episodes: u64,
    /// SIGKILLs during the disturbed run, shared out evenly over learner, planner and
    /// the episode source; about one in three is followed by a second kill of the
    /// restarted process within 0.4 s of its start (counted on top).
    #[arg(long, default_value_t = 20)]
    pub kills: usize,
    /// Seed of both runs (default: the launch file's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Seed of the kill schedule (which process, after which episode, how long after).
    #[arg(long, default_value_t = 1)]
    pub chaos_seed: u64,
    /// Report directory (must not exist; default: `runs/chaos-<unix time>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Do not echo the processes' logs.
    #[arg(short, long)]
    pub quiet: bool,
    /// Directory of the process binaries (default: next to the launcher).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
}

/// One scheduled kill: `delay` after the `after_episodes`-th summary arrived (0: after
/// the run started); with `then_in_startup`, the restarted process is killed once more
/// that long after its start (while it opens its files and creates its bus services).
#[derive(Debug, Clone, PartialEq)]
pub struct Kill {
    /// Episode summaries that must be in before the delay starts.
    pub after_episodes: usize,
    /// Wait after that many summaries arrived.
    pub delay: Duration,
    /// Process name (its launch-file table).
    pub process: String,
    /// Uptime of the restarted process at which it is killed once more.
    pub then_in_startup: Option<Duration>,
}

/// Longest delay of a kill in a process's start-up.
pub const STARTUP_KILL_WITHIN: Duration = Duration::from_millis(400);

/// A kill that happened.
#[derive(Debug, Clone, PartialEq)]
pub struct KillDone {
    /// Seconds since the run started.
    pub at_s: f64,
    /// Process name (its launch-file table).
    pub process: String,
    /// Its process id.
    pub pid: u32,
    /// Episode summaries in at the time.
    pub episodes_done: usize,
    /// How long the process had been running, s.
    pub uptime_s: f64,
    /// It was a follow-up kill in the restarted process's start-up.
    pub in_startup: bool,
}

/// The kill schedule of a disturbed run, and what it did.
#[derive(Debug)]
pub struct KillPlan {
    pending: VecDeque<Kill>,
    /// Follow-up kills: process, when it was killed before, uptime at which to kill the
    /// process started after that.
    startup: Vec<(String, Instant, Duration)>,
    /// When the n-th summary arrived (index 0: the start).
    reached: Vec<Instant>,
    start: Instant,
    done: Vec<KillDone>,
}

impl KillPlan {
    /// `kills` kills shared out evenly over `processes` (in shuffled order), each after a
    /// uniformly drawn episode count in `0..episodes` and a delay in `0..max_delay`; one
    /// in three is followed by a kill in the restarted process's start-up (uniform in
    /// `0..STARTUP_KILL_WITHIN` after its start).
    pub fn seeded(
        seed: u64,
        kills: usize,
        episodes: u64,
        processes: &[String],
        max_delay: Duration,
    ) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut who: Vec<String> = (0..kills)
            .map(|i| processes[i % processes.len()].clone())
            .collect();
        who.shuffle(&mut rng);
        let mut when: Vec<(usize, Duration, Option<Duration>)> = (0..kills)
            .map(|_| {
                let after = rng.random_range(0..episodes.max(1)) as usize;
                let delay = max_delay.mul_f64(rng.random::<f64>());
                let startup = rng
                    .random_bool(1.0 / 3.0)
                    .then(|| STARTUP_KILL_WITHIN.mul_f64(rng.random::<f64>()));
                (after, delay, startup)
            })
            .collect();
        when.sort();
        let pending = when
            .into_iter()
            .zip(who)
            .map(|((after_episodes, delay, then_in_startup), process)| Kill {
                after_episodes,
                delay,
                process,
                then_in_startup,
            })
            .collect();
        let now = Instant::now();
        Self {
            pending,
            startup: Vec::new(),
            reached: vec![now],
            start: now,
            done: Vec::new(),
        }
    }

    /// The kills still to come.
    pub fn pending(&self) -> impl Iterator<Item = &Kill> {
        self.pending.iter()
    }

    /// The kills done so far.
    pub fn done(&self) -> &[KillDone] {
        &self.done
    }

    /// Kills whatever is due with `episodes_done` summaries in. A kill of a process that
    /// is down (waiting for its restart) waits until it is up again, so some land in a
    /// process's start-up.
    pub(crate) fn kill_due(
        &mut self,
        sup: &mut Supervisor,
        episodes_done: usize,
        bar: &ProgressBar,
    ) {
        let now = Instant::now();
        while self.reached.len() <= episodes_done {
            self.reached.push(now);
        }
        let startup = std::mem::take(&mut self.startup);
        for (process, killed, at) in startup {
            match sup.started_at(&process) {
                Some(t) if t > killed && t.elapsed() >= at => {
                    self.kill(sup, &process, episodes_done, true, bar)
                }
                _ => self.startup.push((process, killed, at)),
            }
        }
        while let Some(k) = self.pending.front() {
            let Some(&t) = self.reached.get(k.after_episodes) else {
                return;
            };
            if now < t + k.delay || !sup.is_running(&k.process) {
                return;
            }
            let k = self.pending.pop_front().expect("a front kill");
            self.kill(sup, &k.process, episodes_done, false, bar);
            if let Some(at) = k.then_in_startup {
                self.startup.push((k.process, now, at));
            }
        }
    }

    fn kill(
        &mut self,
        sup: &mut Supervisor,
        process: &str,
        episodes_done: usize,
        in_startup: bool,
        bar: &ProgressBar,
    ) {
        let uptime = sup
            .started_at(process)
            .map_or(Duration::ZERO, |t| t.elapsed());
        let Some(pid) = sup.kill(process) else {
            return;
        };
        let when = if in_startup {
            format!(" {:.0} ms into its start-up", uptime.as_secs_f64() * 1e3)
        } else {
            String::new()
        };
        supervise::say(
            bar,
            format!(
                "chaos: SIGKILL {process} (pid {pid}){when} with {episodes_done} episodes done"
            ),
        );
        tracing::info!(process, pid, episodes_done, in_startup, "chaos: killed");
        self.done.push(KillDone {
            at_s: self.start.elapsed().as_secs_f64(),
            process: process.to_string(),
            pid,
            episodes_done,
            uptime_s: uptime.as_secs_f64(),
            in_startup,
        });
    }
}

/// What the comparison of the two runs found.
#[derive(Debug)]
pub struct ChaosReport {
    /// The report directory (both runs, schedule.csv, kills.csv, chaos.txt).
    pub out: PathBuf,
    /// Episodes of each run.
    pub episodes: u64,
    /// The kills of the disturbed run, in order.
    pub kills: Vec<KillDone>,
    /// Restarts of the disturbed run by process.
    pub restarts: BTreeMap<String, u32>,
    /// Transitions the undisturbed run stored.
    pub expected: usize,
    /// Records in the disturbed run's log.
    pub stored: usize,
    /// (source, episode, stage) of the undisturbed run missing from the disturbed log.
    pub lost: usize,
    /// Records beyond the first of their (source, episode, stage).
    pub duplicated: usize,
    /// Records sharing a (source, stage, seq) with an earlier one.
    pub duplicated_seq: usize,
    /// `None`: equal; otherwise the first difference.
    pub episodes_diff: Option<String>,
    /// The same for the transition logs (record by record).
    pub log_diff: Option<String>,
    /// The same for the model checkpoints (`models/`).
    pub models_diff: Option<String>,
    /// Wall time of the undisturbed run, s.
    pub undisturbed_s: f64,
    /// Wall time of the disturbed run, s.
    pub disturbed_s: f64,
}

impl ChaosReport {
    /// Everything held: nothing lost or doubled, and the runs are equal.
    pub fn passed(&self) -> bool {
        self.lost == 0
            && self.duplicated == 0
            && self.duplicated_seq == 0
            && self.episodes_diff.is_none()
            && self.log_diff.is_none()
            && self.models_diff.is_none()
    }

    /// The report as text.
    pub fn table(&self) -> String {
        let by_process = |counts: &BTreeMap<String, usize>| {
            counts
                .iter()
                .map(|(p, n)| format!("{p} {n}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let mut killed: BTreeMap<String, usize> = BTreeMap::new();
        for k in &self.kills {
            *killed.entry(k.process.clone()).or_default() += 1;
        }
        let restarts: BTreeMap<String, usize> = self
            .restarts
            .iter()
            .map(|(p, n)| (p.clone(), *n as usize))
            .collect();
        let verdict = |d: &Option<String>| match d {
            None => "yes".to_string(),
            Some(why) => format!("NO: {why}"),
        };
        let mut t = String::new();
        let _ = writeln!(t, "episodes           {} per run", self.episodes);
        let _ = writeln!(
            t,
            "kills              {} ({}; {} of them in a start-up)",
            self.kills.len(),
            by_process(&killed),
            self.kills.iter().filter(|k| k.in_startup).count()
        );
        let _ = writeln!(
            t,
            "restarts           {} ({})",
            self.restarts.values().sum::<u32>(),
            by_process(&restarts)
        );
        let _ = writeln!(
            t,
            "transitions        {} expected, {} stored, lost {}, duplicated {} (same seq: {})",
            self.expected, self.stored, self.lost, self.duplicated, self.duplicated_seq
        );
        let _ = writeln!(
            t,
            "episodes.csv equal to the undisturbed run (timing, restarts aside): {}",
            verdict(&self.episodes_diff)
        );
        let _ = writeln!(
            t,
            "transition log equal to the undisturbed run: {}",
            verdict(&self.log_diff)
        );
        let _ = writeln!(
            t,
            "model checkpoints equal to the undisturbed run: {}",
            verdict(&self.models_diff)
        );
        let _ = writeln!(
            t,
            "time               undisturbed {:.0} s, disturbed {:.0} s",
            self.undisturbed_s, self.disturbed_s
        );
        let _ = writeln!(t, "report             {}", self.out.display());
        t
    }
}

/// Runs `launcher chaos`: prints the report, and fails unless it passed.
pub fn run_chaos(args: &ChaosArgs) -> Result<ChaosReport> {
    if args.kills == 0 {
        bail!("--kills must be at least 1");
    }
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/chaos-{}", unix_time())));
    if out.exists() {
        bail!(
            "{} exists already; name a new report directory",
            out.display()
        );
    }
    let launch = crate::config::LaunchFile::load(&args.launch_file)?;
    launch.validate()?;
    launch.check_process_tables()?;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let base = RunArgs {
        launch_file: args.launch_file.clone(),
        run_dir: None,
        seed: args.seed,
        episodes: Some(args.episodes),
        model: None,
        feature_set: None,
        target: None,
        lock_step: Some(true),
        quiet: args.quiet,
        bin_dir: args.bin_dir.clone(),
        max_restarts: None,
        host: None,
        print_config: false,
    };
    let processes: Vec<String> = launch
        .process_tables()
        .into_iter()
        .map(|(name, _)| name)
        .collect();

    eprintln!("chaos: the undisturbed run");
    let clock = Instant::now();
    let calm = run(&RunArgs {
        run_dir: Some(out.join("undisturbed")),
        ..base.clone()
    })?;
    let undisturbed_s = clock.elapsed().as_secs_f64();
    let per_episode = Duration::from_secs_f64(undisturbed_s / args.episodes as f64);
    let mut plan = KillPlan::seeded(
        args.chaos_seed,
        args.kills,
        args.episodes,
        &processes,
        per_episode,
    );
    write_schedule(&out.join("schedule.csv"), plan.pending())?;

    eprintln!(
        "chaos: the disturbed run ({} kills over {})",
        args.kills,
        processes.join(", ")
    );
    let clock = Instant::now();
    let stormy = run_with(
        &RunArgs {
            run_dir: Some(out.join("disturbed")),
            // A process can be killed twice per scheduled kill (once in its start-up).
            max_restarts: Some(2 * args.kills as u32 + 3),
            ..base
        },
        Some(&mut plan),
    )?;
    let disturbed_s = clock.elapsed().as_secs_f64();
    write_kills(&out.join("kills.csv"), plan.done())?;

    let report = compare(
        &calm.run_dir,
        &stormy.run_dir,
        ChaosReport {
            out: out.clone(),
            episodes: args.episodes,
            kills: plan.done().to_vec(),
            restarts: stormy.restarts,
            expected: 0,
            stored: 0,
            lost: 0,
            duplicated: 0,
            duplicated_seq: 0,
            episodes_diff: None,
            log_diff: None,
            models_diff: None,
            undisturbed_s,
            disturbed_s,
        },
    )?;
    let table = report.table();
    std::fs::write(out.join("chaos.txt"), &table)?;
    println!("{table}");
    if !report.passed() {
        bail!("the disturbed run lost, doubled or changed something (see above)");
    }
    Ok(report)
}

fn write_schedule<'a>(path: &Path, kills: impl Iterator<Item = &'a Kill>) -> Result<()> {
    let mut text = String::from("after_episodes,delay_s,process,then_in_startup_s\n");
    for k in kills {
        let _ = writeln!(
            text,
            "{},{:.3},{},{}",
            k.after_episodes,
            k.delay.as_secs_f64(),
            k.process,
            k.then_in_startup
                .map_or(String::new(), |d| format!("{:.3}", d.as_secs_f64()))
        );
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn write_kills(path: &Path, kills: &[KillDone]) -> Result<()> {
    let mut text = String::from("at_s,process,pid,episodes_done,uptime_s,in_startup\n");
    for k in kills {
        let _ = writeln!(
            text,
            "{:.3},{},{},{},{:.3},{}",
            k.at_s,
            k.process,
            k.pid,
            k.episodes_done,
            k.uptime_s,
            u8::from(k.in_startup)
        );
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Fills the counts and differences of `report` from the two run directories.
fn compare(calm: &Path, stormy: &Path, mut report: ChaosReport) -> Result<ChaosReport> {
    let calm_log = transitions_log::read(&calm.join(transitions_log::LOG_FILE))?.records;
    let stormy_log = transitions_log::read(&stormy.join(transitions_log::LOG_FILE))?.records;
    let key = |r: &transitions_log::LogRecord| (r.source, r.episode, r.stage);
    let expected: BTreeSet<_> = calm_log.iter().map(key).collect();
    let got: BTreeSet<_> = stormy_log.iter().map(key).collect();
    let seqs: BTreeSet<_> = stormy_log
        .iter()
        .map(|r| (r.source, r.stage, r.seq))
        .collect();
    report.expected = calm_log.len();
    report.stored = stormy_log.len();
    report.lost = expected.difference(&got).count();
    report.duplicated = stormy_log.len() - got.len();
    report.duplicated_seq = stormy_log.len() - seqs.len();
    report.log_diff = first_difference(&calm_log, &stormy_log, |i, a, b| {
        format!(
            "record {i}: episode {} stage {} seq {} vs episode {} stage {} seq {}",
            a.episode, a.stage, a.seq, b.episode, b.stage, b.seq
        )
    });
    report.episodes_diff =
        episodes_difference(&calm.join("episodes.csv"), &stormy.join("episodes.csv"))?;
    report.models_diff = models_difference(&calm.join("models"), &stormy.join("models"))?;
    Ok(report)
}

/// The first index where `a` and `b` differ, described by `what`, or their lengths.
fn first_difference<T: PartialEq>(
    a: &[T],
    b: &[T],
    what: impl Fn(usize, &T, &T) -> String,
) -> Option<String> {
    if let Some((i, (x, y))) = a.iter().zip(b).enumerate().find(|(_, (x, y))| x != y) {
        return Some(what(i, x, y));
    }
    (a.len() != b.len()).then(|| format!("{} vs {} entries", a.len(), b.len()))
}

/// The first cell (outside the timing and restart columns) where two episodes.csv differ.
pub fn episodes_difference(a: &Path, b: &Path) -> Result<Option<String>> {
    let read = |p: &Path| -> Result<Vec<Vec<String>>> {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        Ok(text
            .lines()
            .map(|l| l.split(',').map(String::from).collect())
            .collect())
    };
    let (a, b) = (read(a)?, read(b)?);
    let (Some(head_a), Some(head_b)) = (a.first(), b.first()) else {
        return Ok(Some("an empty episodes.csv".into()));
    };
    if head_a != head_b {
        return Ok(Some("other columns".into()));
    }
    let compared: Vec<usize> = (0..head_a.len())
        .filter(|&c| !NOT_SEED_COLUMNS.contains(&head_a[c].as_str()))
        .collect();
    let pick = |rows: &[Vec<String>]| -> Vec<Vec<String>> {
        rows.iter()
            .skip(1)
            .map(|r| compared.iter().filter_map(|&c| r.get(c).cloned()).collect())
            .collect()
    };
    let (ra, rb) = (pick(&a), pick(&b));
    Ok(first_difference(&ra, &rb, |i, x, y| {
        let c = (0..x.len()).find(|&c| x.get(c) != y.get(c)).unwrap_or(0);
        format!(
            "episode {i}, column {}: {} vs {}",
            head_a[compared[c]],
            x.get(c).map_or("-", String::as_str),
            y.get(c).map_or("-", String::as_str)
        )
    }))
}

/// The first model file that differs between two `models/` directories.
fn models_difference(a: &Path, b: &Path) -> Result<Option<String>> {
    let files = |d: &Path| -> Result<BTreeMap<String, Vec<u8>>> {
        let mut m = BTreeMap::new();
        for e in std::fs::read_dir(d).with_context(|| format!("reading {}", d.display()))? {
            let e = e?;
            if e.file_type()?.is_file() {
                m.insert(
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read(e.path())?,
                );
            }
        }
        Ok(m)
    };
    let (fa, fb) = (files(a)?, files(b)?);
    if fa.keys().ne(fb.keys()) {
        return Ok(Some(format!(
            "other files: {:?} vs {:?}",
            fa.keys().collect::<Vec<_>>(),
            fb.keys().collect::<Vec<_>>()
        )));
    }
    Ok(fa
        .iter()
        .find(|(name, bytes)| fb.get(*name) != Some(bytes))
        .map(|(name, _)| format!("{name} differs")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_schedule_shares_kills_evenly_and_is_reproducible() {
        let procs: Vec<String> = ["simulator", "learner", "planner"].map(String::from).into();
        let a = KillPlan::seeded(7, 20, 60, &procs, Duration::from_secs(2));
        let b = KillPlan::seeded(7, 20, 60, &procs, Duration::from_secs(2));
        let ka: Vec<_> = a.pending().cloned().collect();
        assert_eq!(ka, b.pending().cloned().collect::<Vec<_>>());
        assert_eq!(ka.len(), 20);
        for p in &procs {
            let n = ka.iter().filter(|k| &k.process == p).count();
            assert!((6..=7).contains(&n), "{p}: {n}");
        }
        assert!(
            ka.windows(2)
                .all(|w| (w[0].after_episodes, w[0].delay) <= (w[1].after_episodes, w[1].delay))
        );
        assert!(
            ka.iter()
                .all(|k| k.after_episodes < 60 && k.delay < Duration::from_secs(2))
        );
        let startup = ka.iter().filter(|k| k.then_in_startup.is_some()).count();
        assert!(
            (2..=12).contains(&startup),
            "{startup} start-up kills of 20"
        );
        assert!(
            ka.iter()
                .filter_map(|k| k.then_in_startup)
                .all(|d| d < STARTUP_KILL_WITHIN)
        );
        let c = KillPlan::seeded(8, 20, 60, &procs, Duration::from_secs(2));
        assert_ne!(ka, c.pending().cloned().collect::<Vec<_>>());
    }

    #[test]
    fn episodes_differing_only_in_timing_and_restarts_are_equal() {
        let d = std::env::temp_dir().join(format!("tl-chaos-csv-{}", std::process::id()));
        std::fs::create_dir_all(&d).expect("dir");
        let head = "episode,return,plan_time_ms,wall_time_s,restarts";
        let a = d.join("a.csv");
        let b = d.join("b.csv");
        std::fs::write(&a, format!("{head}\n0,-1.5,3.0,1.0,0\n1,-0.5,2.0,1.0,0\n")).expect("w");
        std::fs::write(&b, format!("{head}\n0,-1.5,9.0,4.0,2\n1,-0.5,1.0,3.0,5\n")).expect("w");
        assert_eq!(episodes_difference(&a, &b).expect("read"), None);
        std::fs::write(&b, format!("{head}\n0,-1.5,9.0,4.0,2\n1,-0.6,1.0,3.0,5\n")).expect("w");
        let diff = episodes_difference(&a, &b).expect("read").expect("differs");
        assert!(
            diff.contains("episode 1") && diff.contains("return"),
            "{diff}"
        );
        std::fs::write(&b, format!("{head}\n0,-1.5,9.0,4.0,2\n")).expect("w");
        assert!(episodes_difference(&a, &b).expect("read").is_some());
        let _ = std::fs::remove_dir_all(&d);
    }
}
