//! Processes killed in the middle of a run. A simulator killed mid-episode is restarted
//! at that episode, resumes from the learner's ack, re-runs the episode without sending
//! the stages the learner already has, and the run completes with every (episode, stage)
//! in the transition log exactly once. A killed planner comes back with its memory of
//! past episodes, so no lock-step request waits for a summary that was sent before.

use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};
use tasklevel_learner::transitions_log;
use tasklevel_system_tests::{Harness, bin_path, read_csv, spawn_launcher};

/// Pid of the process running binary `name` with `run_dir` among its arguments.
fn find_process(name: &str, run_dir: &Path) -> Result<Option<u32>> {
    let bin = bin_path(name)?;
    let (bin, dir) = (bin.to_string_lossy(), run_dir.to_string_lossy());
    for entry in std::fs::read_dir("/proc")? {
        let entry = entry?;
        let Some(pid) = entry
            .file_name()
            .to_str()
            .and_then(|s| s.parse::<u32>().ok())
        else {
            continue;
        };
        let Ok(raw) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = raw
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if args.first().is_some_and(|a| *a == bin) && args.iter().any(|a| *a == dir) {
            return Ok(Some(pid));
        }
    }
    Ok(None)
}

fn launch_file(h: &Harness, episodes: u64) -> Result<std::path::PathBuf> {
    let file = h.dir.join("restart.toml");
    std::fs::write(
        &file,
        format!(
            "[run]\nname = \"restart\"\nruns_dir = \"{}\"\nseed = 3\nepisodes = {episodes}\n\
             model = \"lwr\"\nmax_restarts = 2\n\n[simulator]\nparticles = 100\n\n\
             [planner]\nrandom_starts = 4\nscreening = 64\nrefine_levels = 0\nmax_iterations = 20\n\
             explore_until_poured = 0.5\n",
            h.dir.join("runs").display()
        ),
    )?;
    Ok(file)
}

fn kill(pid: u32) -> Result<()> {
    std::process::Command::new("kill")
        .args(["-KILL", &pid.to_string()])
        .status()?;
    Ok(())
}

#[test]
fn a_killed_simulator_re_runs_its_episode_without_storing_a_stage_twice() -> Result<()> {
    let h = Harness::new("restart", Duration::from_secs(300))?;
    let episodes = 6;
    let file = launch_file(&h, episodes)?;
    let run_dir = h.dir.join("run");
    let mut launcher = spawn_launcher(&h, &file, &run_dir)?;

    // Kill the simulator once the learner holds stage 1 of episode 2 (and before it
    // holds stage 3): the episode is interrupted after some of its stages were stored.
    let log_path = run_dir.join(transitions_log::LOG_FILE);
    let until = Instant::now() + Duration::from_secs(180);
    let killed_after = loop {
        if Instant::now() > until {
            bail!("episode 2 never got to stage 1:\n{}", launcher.output());
        }
        if let Ok(status) = launcher.wait_exit(Duration::ZERO) {
            bail!(
                "the launcher exited ({status}) before the kill:\n{}",
                launcher.output()
            );
        }
        let stored = match transitions_log::read(&log_path) {
            Ok(p) => p.records,
            Err(_) => Vec::new(),
        };
        if let Some(r) = stored.iter().find(|r| r.episode == 2 && r.stage >= 1) {
            kill(find_process("simulator", &run_dir)?.context("no simulator running")?)?;
            break (r.episode, r.stage);
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let status = launcher.wait_exit(h.left().saturating_sub(Duration::from_secs(5)))?;
    let out = launcher.output();
    assert!(status.success(), "launcher failed ({status}):\n{out}");

    let csv = read_csv(&run_dir.join("episodes.csv"))?;
    assert_eq!(csv.rows.len() as u64, episodes, "one row per episode");
    let sim_log = std::fs::read_to_string(run_dir.join("logs/simulator.log"))?;
    assert!(
        sim_log.contains("not sent again"),
        "killed after episode {killed_after:?}: the restarted simulator should skip the \
         stored stages of the re-run episode\n{sim_log}\n{out}"
    );

    // Exactly once per (episode, stage), and nothing else.
    let records = transitions_log::read(&log_path)?.records;
    let mut seen: BTreeMap<(u64, u32), usize> = BTreeMap::new();
    for r in &records {
        *seen.entry((r.episode, r.stage)).or_default() += 1;
    }
    let doubled: Vec<_> = seen.iter().filter(|(_, n)| **n > 1).collect();
    assert!(doubled.is_empty(), "stored twice: {doubled:?}");
    assert_eq!(records.len() as u64, 4 * episodes, "{seen:?}");
    let learner_log = std::fs::read_to_string(run_dir.join("logs/learner.log"))?;
    assert!(
        !learner_log.contains("stored already"),
        "the learner had to refuse a re-sent stage:\n{learner_log}"
    );
    Ok(())
}

#[test]
fn a_killed_planner_comes_back_with_its_memory_of_past_episodes() -> Result<()> {
    let h = Harness::new("replan", Duration::from_secs(300))?;
    let episodes = 6;
    let file = launch_file(&h, episodes)?;
    let run_dir = h.dir.join("run");
    let mut launcher = spawn_launcher(&h, &file, &run_dir)?;
    // Kill the planner once three episodes are done.
    let memory = run_dir.join("planner-episodes.jsonl");
    let until = Instant::now() + Duration::from_secs(180);
    loop {
        if Instant::now() > until {
            bail!("three episodes never finished:\n{}", launcher.output());
        }
        if let Ok(status) = launcher.wait_exit(Duration::ZERO) {
            bail!(
                "the launcher exited ({status}) before the kill:\n{}",
                launcher.output()
            );
        }
        let done = std::fs::read_to_string(&memory).map_or(0, |t| t.lines().count());
        if done >= 3 {
            kill(find_process("planner", &run_dir)?.context("no planner running")?)?;
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let status = launcher.wait_exit(h.left().saturating_sub(Duration::from_secs(5)))?;
    let out = launcher.output();
    assert!(status.success(), "launcher failed ({status}):\n{out}");
    assert_eq!(
        read_csv(&run_dir.join("episodes.csv"))?.rows.len() as u64,
        episodes
    );
    let log = std::fs::read_to_string(run_dir.join("logs/planner.log"))?;
    assert!(log.contains("remembered past episodes"), "{log}");
    assert!(
        !log.contains("timed out"),
        "a request waited for a lost summary:\n{log}"
    );
    let remembered = std::fs::read_to_string(&memory)?;
    assert_eq!(remembered.lines().count() as u64, episodes, "{remembered}");
    Ok(())
}
