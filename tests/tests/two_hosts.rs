//! Two "hosts" on one machine: the simulator's launcher on one bus, the learner's and
//! planner's on another, a tunnel each, Zenoh peers on loopback TCP. A short lock-step
//! run gives the episodes of the single-host run with the same seed; with each tunnel
//! killed and restarted mid-run, nothing is lost and nothing stored twice.

use anyhow::{Context, Result, bail};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tasklevel_learner::transitions_log;
use tasklevel_system_tests::{
    Harness, Proc, assert_same_episodes, bin_path, read_csv, run_launcher,
};

const EPISODES: u64 = 4;

/// The short run's launch file with `run_keys` (lines of `[run]`); with `port`, spread
/// over hosts robot (simulator, listening on the port) and trainer (learner and planner,
/// connecting to it).
fn launch_file(dir: &Path, port: Option<u16>, run_keys: &str) -> Result<PathBuf> {
    let hosts = match port {
        None => String::new(),
        Some(p) => format!(
            "[hosts.robot]\nprocesses = [\"simulator\"]\nlisten = [\"tcp/127.0.0.1:{p}\"]\n\n\
             [hosts.trainer]\nprocesses = [\"learner\", \"planner\"]\n\
             connect = [\"tcp/127.0.0.1:{p}\"]\n\n"
        ),
    };
    let name = port.map_or("one-host".to_string(), |p| format!("two-hosts-{p}"));
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(
        &path,
        format!(
            "[run]\nname = \"short\"\nruns_dir = \"{}\"\nseed = 3\n\
             {run_keys}\n\n{hosts}[simulator]\nparticles = 100\n\n\
             [learner]\nnn_preset = \"fast\"\n\n[planner]\nrandom_starts = 8\nscreening = 64\n\
             refine_levels = 0\nmax_iterations = 40\n",
            dir.join("runs").display()
        ),
    )?;
    Ok(path)
}

/// A TCP port of the loopback that was free a moment ago.
fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// The two hosts' launchers of `file`, started with `--host robot` and `--host
/// trainer` into `<tag>-robot` and `<tag>-trainer` of the test's directory.
struct Hosts {
    robot: PathBuf,
    trainer: PathBuf,
    robot_launcher: Proc,
    trainer_launcher: Proc,
}

impl Hosts {
    fn start(h: &Harness, file: &Path, tag: &str) -> Result<Self> {
        let spawn = |host: &str, run_dir: &Path| {
            h.spawn_path(
                &bin_path("launcher")?,
                host,
                &[
                    &file.to_string_lossy(),
                    "--host",
                    host,
                    "--run-dir",
                    &run_dir.to_string_lossy(),
                    "--quiet",
                ],
            )
        };
        let robot = h.dir.join(format!("{tag}-robot"));
        let trainer = h.dir.join(format!("{tag}-trainer"));
        Ok(Self {
            robot_launcher: spawn("robot", &robot)?,
            trainer_launcher: spawn("trainer", &trainer)?,
            robot,
            trainer,
        })
    }

    /// Waits for both launchers to succeed.
    fn finish(&mut self, h: &Harness) -> Result<()> {
        for p in [&mut self.robot_launcher, &mut self.trainer_launcher] {
            let status = p.wait_exit(h.left().saturating_sub(Duration::from_secs(5)))?;
            if !status.success() {
                bail!(
                    "launcher pid {} failed ({status}):\n{}",
                    p.pid(),
                    p.output()
                );
            }
        }
        Ok(())
    }
}

/// Waits until `run_dir`'s episodes.csv has `rows` rows.
fn wait_rows(run_dir: &Path, rows: usize, launcher: &Proc) -> Result<()> {
    let start = Instant::now();
    while read_csv(&run_dir.join("episodes.csv")).map_or(0, |c| c.rows.len()) < rows {
        if start.elapsed() > Duration::from_secs(120) {
            bail!(
                "fewer than {rows} episodes after 120 s:\n{}",
                launcher.output()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}

/// SIGKILLs the tunnel the launcher started for `run_dir`.
fn kill_tunnel(run_dir: &Path) -> Result<()> {
    let pattern = format!("tunnel --config {}", run_dir.join("tunnel.toml").display());
    let killed = std::process::Command::new("pkill")
        .args(["-KILL", "-f", &pattern])
        .status()
        .context("pkill")?;
    if !killed.success() {
        bail!("no tunnel process matched {pattern:?}");
    }
    Ok(())
}

/// Every transition of the run (episodes 0..`per_source` of each of `sources`) is in the
/// trainer's log exactly once.
fn assert_every_transition_once(trainer: &Path, sources: &[u32], per_source: u64) -> Result<()> {
    let records = transitions_log::read(&trainer.join(transitions_log::LOG_FILE))?.records;
    let by_stage: BTreeSet<_> = records
        .iter()
        .map(|r| (r.source, r.episode, r.stage))
        .collect();
    let by_seq: BTreeSet<_> = records.iter().map(|r| (r.source, r.stage, r.seq)).collect();
    let want: BTreeSet<_> = sources
        .iter()
        .flat_map(|&s| (0..per_source).flat_map(move |e| (0..4u32).map(move |n| (s, e, n))))
        .collect();
    assert_eq!(by_stage, want, "(source, episode, stage) stored");
    assert_eq!(records.len(), want.len(), "a transition stored twice");
    assert_eq!(
        by_seq.len(),
        records.len(),
        "a (source, stage, seq) stored twice"
    );
    Ok(())
}

#[test]
fn a_run_over_two_hosts_equals_the_single_host_run_and_survives_a_tunnel_restart() -> Result<()> {
    let h = Harness::new("hosts", Duration::from_secs(400))?;
    let one = h.dir.join("one-host");
    run_launcher(
        &h,
        &launch_file(
            &h.dir,
            None,
            &format!("max_restarts = 0\nepisodes = {EPISODES}"),
        )?,
        &one,
    )?;
    let single = read_csv(&one.join("episodes.csv"))?;
    assert_eq!(single.rows.len() as u64, EPISODES);

    // Two hosts, undisturbed.
    let file = launch_file(
        &h.dir,
        Some(free_port()?),
        &format!("max_restarts = 0\nepisodes = {EPISODES}"),
    )?;
    let mut hosts = Hosts::start(&h, &file, "calm")?;
    hosts.finish(&h)?;
    let (robot, trainer) = (&hosts.robot, &hosts.trainer);
    for dir in [&robot, &trainer] {
        let csv = read_csv(&dir.join("episodes.csv"))?;
        assert_same_episodes(&single, &csv, &format!("single host vs {}", dir.display()));
    }
    assert!(
        !robot.join(transitions_log::LOG_FILE).exists(),
        "the robot host ran a learner"
    );
    assert_every_transition_once(trainer, &[1], EPISODES)?;
    let tunnel_log = std::fs::read_to_string(robot.join("logs/tunnel.log"))?;
    assert!(tunnel_log.contains("tunnel up"), "{tunnel_log}");

    // Again, with the robot's tunnel SIGKILLed once the first episode is in and the
    // trainer's once the second is.
    let file = launch_file(
        &h.dir,
        Some(free_port()?),
        &format!("max_restarts = 2\nepisodes = {EPISODES}"),
    )?;
    let mut hosts = Hosts::start(&h, &file, "killed")?;
    let (robot, trainer) = (hosts.robot.clone(), hosts.trainer.clone());
    wait_rows(&robot, 1, &hosts.robot_launcher)?;
    kill_tunnel(&robot)?;
    wait_rows(&trainer, 2, &hosts.trainer_launcher)?;
    kill_tunnel(&trainer)?;
    hosts.finish(&h)?;
    for dir in [&robot, &trainer] {
        let csv = read_csv(&dir.join("episodes.csv"))?;
        assert_same_episodes(
            &single,
            &csv,
            &format!("single host vs {} (tunnel killed)", dir.display()),
        );
    }
    assert_every_transition_once(&trainer, &[1], EPISODES)?;
    for dir in [&robot, &trainer] {
        let starts = std::fs::read_to_string(dir.join("logs/tunnel.log"))?
            .matches("tunnel up")
            .count();
        assert_eq!(
            starts,
            2,
            "{}: the killed tunnel was not restarted once",
            dir.display()
        );
    }
    Ok(())
}

#[test]
fn two_free_running_simulators_on_one_host_feed_the_learner_and_planner_of_another() -> Result<()> {
    let h = Harness::new("hostsk2", Duration::from_secs(300))?;
    let per_source = 3;
    let file = launch_file(
        &h.dir,
        Some(free_port()?),
        &format!(
            "max_restarts = 0\nsimulators = 2\nlock_step = false\nepisodes = {}",
            2 * per_source
        ),
    )?;
    let mut hosts = Hosts::start(&h, &file, "calm")?;
    hosts.finish(&h)?;
    let (robot, trainer) = (&hosts.robot, &hosts.trainer);
    for dir in [&robot, &trainer] {
        let csv = read_csv(&dir.join("episodes.csv"))?;
        let mut seen: Vec<(String, String)> = csv
            .rows
            .iter()
            .map(|r| (r["source"].clone(), r["episode"].clone()))
            .collect();
        seen.sort();
        let want: Vec<(String, String)> = ["1", "2"]
            .iter()
            .flat_map(|s| (0..per_source).map(move |e| (s.to_string(), e.to_string())))
            .collect();
        assert_eq!(seen, want, "{}: episodes by source", dir.display());
    }
    assert_every_transition_once(trainer, &[1, 2], per_source)?;
    // The planner answered both sources through the tunnels, as themselves.
    let plans = std::fs::read_to_string(trainer.join("logs/planner.log"))?;
    for s in [1, 2] {
        let n = plans.matches(&format!("plan source={s} ")).count() as u64;
        assert_eq!(n, 2 * per_source, "plans for source {s}");
    }
    Ok(())
}
