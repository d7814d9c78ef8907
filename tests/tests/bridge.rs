//! The hardware bridge in a running system: launcher + learner + planner + bridge, with
//! the simulator (`--robot`) or the Python reference client as the robot. The bridge must
//! add nothing and lose nothing: a run through it equals the plain simulator run of the
//! same seed, and a robot that drops its connection mid-episode leaves an aborted episode
//! whose completed stages are kept.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tasklevel_system_tests::{
    Harness, Proc, assert_same_episodes, read_csv, replay_counts, run_launcher, spawn_launcher,
};

/// The project's settings, but planned from the 4th episode on (no exploration rule:
/// on 100 spheres the first episodes may pour nothing at all), so the few episodes
/// compared include planned ones.
const LEARNER_PLANNER: &str = "[learner]\nnn_preset = \"fast\"\nerror_targets = \"cross_validated\"\n\
    error_neg_weight = 1.0\nlinear_ridge = 1.0\ndisagreement = 0.1\n\n[planner]\nrandom_starts = 8\nscreening = 64\n\
    refine_levels = 0\nmax_iterations = 40\nexploration = \"space_filling\"\n";

fn launch_file(dir: &Path, name: &str, episodes: u64, seed: u64, source: &str) -> Result<PathBuf> {
    launch_file_with(dir, name, episodes, seed, source, "")
}

/// [`launch_file`] with more `[run]` keys (`run_keys`, TOML lines).
fn launch_file_with(
    dir: &Path,
    name: &str,
    episodes: u64,
    seed: u64,
    source: &str,
    run_keys: &str,
) -> Result<PathBuf> {
    let path = dir.join(format!("{name}.toml"));
    let source_table = match source {
        "bridge" => "[bridge]\nlisten = \"127.0.0.1:0\"\nrobot_timeout_s = 60.0\n",
        _ => "[simulator]\nparticles = 100\n",
    };
    std::fs::write(
        &path,
        format!(
            "[run]\nname = \"{name}\"\nruns_dir = \"{}\"\nseed = {seed}\nepisodes = {episodes}\n\
             max_restarts = 0\nprocesses = [\"learner\", \"planner\", \"{source}\"]\n{run_keys}\n{source_table}\n{LEARNER_PLANNER}",
            dir.join("runs").display()
        ),
    )?;
    Ok(path)
}

/// Starts the launcher and waits until its bridge listens; returns the launcher and the
/// bridge's address.
fn start_bridge_run(h: &Harness, file: &Path, run_dir: &Path) -> Result<(Proc, String)> {
    let mut p = spawn_launcher(h, file, run_dir)?;
    let addr_file = run_dir.join("bridge.addr");
    let start = Instant::now();
    while !addr_file.is_file() {
        if start.elapsed() > Duration::from_secs(60) {
            bail!(
                "the bridge never wrote {}:\n{}",
                addr_file.display(),
                p.output()
            );
        }
        // A launcher that gave up (e.g. a missing binary) says why.
        if let Ok(status) = p.wait_exit(Duration::from_millis(50)) {
            bail!(
                "the launcher exited ({status}) before its bridge listened:\n{}",
                p.output()
            );
        }
    }
    let addr = std::fs::read_to_string(&addr_file)?.trim().to_string();
    Ok((p, addr))
}

fn wait_success(h: &Harness, p: &mut Proc, what: &str) -> Result<()> {
    let status = p.wait_exit(h.left().saturating_sub(Duration::from_secs(5)))?;
    if !status.success() {
        bail!("{what} failed ({status}):\n{}", p.output());
    }
    Ok(())
}

#[test]
fn a_run_through_the_bridge_equals_the_plain_simulator_run() -> Result<()> {
    let h = Harness::new("bridge-sim", Duration::from_secs(420))?;
    let (episodes, seed) = (5, 11);
    let plain_dir = h.dir.join("plain");
    run_launcher(
        &h,
        &launch_file(&h.dir, "plain", episodes, seed, "simulator")?,
        &plain_dir,
    )?;

    let bridged_dir = h.dir.join("bridged");
    let file = launch_file(&h.dir, "bridged", episodes, seed, "bridge")?;
    let (mut launcher, addr) = start_bridge_run(&h, &file, &bridged_dir)?;
    // The robot: the simulator with the plain run's config (same spheres and seeds).
    let sim_config = plain_dir.join("simulator.toml");
    let mut robot = h.spawn(
        "simulator",
        &[
            "--robot",
            &addr,
            "--config",
            &sim_config.to_string_lossy(),
            "--quiet",
        ],
    )?;
    wait_success(&h, &mut robot, "simulator --robot")?;
    wait_success(&h, &mut launcher, "launcher with the bridge")?;

    let (a, b) = (
        read_csv(&plain_dir.join("episodes.csv"))?,
        read_csv(&bridged_dir.join("episodes.csv"))?,
    );
    assert_eq!(a.rows.len(), episodes as usize);
    assert_same_episodes(&a, &b, "plain vs bridged");
    assert!(
        a.rows.iter().any(|r| r["exploratory"] == "0"),
        "no planned episode to compare"
    );
    assert_eq!(
        replay_counts(&h, &bridged_dir, "replay")?,
        vec![episodes; 4]
    );
    Ok(())
}

#[test]
fn the_python_client_runs_episodes_and_a_dropped_one_is_recorded_aborted() -> Result<()> {
    let h = Harness::new("bridge-py", Duration::from_secs(300))?;
    let episodes = 5;
    let run_dir = h.dir.join("run");
    // A robot that tips and shakes, on a run with both: the planner picks after the move.
    let file = launch_file_with(
        &h.dir,
        "py",
        episodes,
        3,
        "bridge",
        "strategies = [\"tip\", \"shake\"]\n",
    )?;
    let (mut launcher, addr) = start_bridge_run(&h, &file, &run_dir)?;
    let port = addr.rsplit(':').next().context("bridge address")?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/robot_client.py");
    let mut client = h.spawn_path(
        Path::new("python3"),
        "robot_client.py",
        &[
            &script.to_string_lossy(),
            "--demo",
            "--port",
            port,
            "--break-episode",
            "1",
            "--strategies",
            "tip,shake",
        ],
    )?;
    wait_success(&h, &mut client, "the Python client")?;
    wait_success(&h, &mut launcher, "launcher with the bridge")?;
    let csv = read_csv(&run_dir.join("episodes.csv"))?;
    assert_eq!(csv.rows.len(), episodes as usize);
    let aborted: Vec<&str> = csv.rows.iter().map(|r| r["aborted"].as_str()).collect();
    assert_eq!(
        aborted,
        vec!["0", "1", "0", "0", "0"],
        "episode 1 was broken off after x1"
    );
    // Each whole episode poured by one strategy, its actions with it.
    let whole: Vec<_> = csv.rows.iter().filter(|r| r["aborted"] == "0").collect();
    let shaken = whole.iter().filter(|r| r["strategy"] == "shake").count() as u64;
    for r in &whole {
        let amplitude: f64 = r["shake_amplitude"].parse()?;
        match r["strategy"].as_str() {
            "shake" => assert!((0.002..=0.012).contains(&amplitude), "{r:?}"),
            "tip" => assert!(amplitude.is_nan(), "{r:?}"),
            other => bail!("strategy {other:?}"),
        }
    }
    assert!(shaken > 0, "the untried strategy is explored first");
    // The broken episode's grasp is real data; its move never ended. Tipping's flow
    // model learned the tipped episodes, shaking's the shaken, amounts both.
    assert_eq!(
        replay_counts(&h, &run_dir, "replay")?,
        vec![5, 4, 4 - shaken, 4, shaken]
    );
    let out = client.output();
    assert!(out.contains("episode 4: return"), "{out}");
    Ok(())
}
