//! Chaos: `launcher chaos` runs a 20-episode lock-step run twice with one seed, the second
//! time while a seeded schedule SIGKILLs learner, planner and simulator (twice each, at
//! random moments of random episodes, some once more in the restarted process's start-up). Checked here from the files, not from the
//! command's own verdict: every transition is in the log exactly once, and episodes.csv
//! (timing and restart columns aside), the transition log and the final model
//! checkpoints equal the undisturbed run's.

use anyhow::{Context, Result, bail};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::Duration;
use tasklevel_learner::transitions_log;
use tasklevel_system_tests::{Harness, assert_same_episodes, bin_path, num, read_csv};

fn launch_file(h: &Harness) -> Result<std::path::PathBuf> {
    let file = h.dir.join("chaos.toml");
    std::fs::write(
        &file,
        format!(
            "[run]\nname = \"chaos\"\nruns_dir = \"{}\"\nseed = 5\nepisodes = 20\n\n\
             [simulator]\nparticles = 100\n\n\
             [learner]\nnn_preset = \"fast\"\nerror_targets = \"cross_validated\"\n\
             error_neg_weight = 1.0\nlinear_ridge = 1.0\ndisagreement = 0.1\n\n\
             [planner]\nrandom_starts = 8\nscreening = 64\nrefine_levels = 0\n\
             max_iterations = 40\nexploration = \"space_filling\"\n\
             explore_until_poured = 0.5\nkeep_best_within_sd = 1.0\n",
            h.dir.join("runs").display()
        ),
    )?;
    Ok(file)
}

fn model_files(dir: &Path) -> Result<BTreeMap<String, Vec<u8>>> {
    let mut m = BTreeMap::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("{}", dir.display()))? {
        let e = e?;
        m.insert(
            e.file_name().to_string_lossy().into_owned(),
            std::fs::read(e.path())?,
        );
    }
    Ok(m)
}

#[test]
fn a_run_with_processes_killed_at_random_equals_the_undisturbed_one() -> Result<()> {
    let h = Harness::new("chaos", Duration::from_secs(600))?;
    let file = launch_file(&h)?;
    let out = h.dir.join("report");
    let mut p = h.spawn_path(
        &bin_path("launcher")?,
        "launcher",
        &[
            "chaos",
            &file.to_string_lossy(),
            "--episodes",
            "20",
            "--kills",
            "6",
            "--chaos-seed",
            "3",
            "--out",
            &out.to_string_lossy(),
            "--quiet",
        ],
    )?;
    let status = p.wait_exit(h.left().saturating_sub(Duration::from_secs(5)))?;
    let text = p.output();
    if !status.success() {
        // The verdict, the errors and the report, before and after the whole output (a
        // long log is cut in the middle where CI shows it).
        let key: Vec<&str> = text
            .lines()
            .filter(|l| {
                l.contains("Error")
                    || l.contains("ERROR")
                    || l.contains(": no")
                    || l.contains("lost")
            })
            .collect();
        let key = key.join("\n");
        let report = std::fs::read_to_string(out.join("chaos.txt")).unwrap_or_default();
        panic!(
            "launcher chaos failed ({status}):\n{key}\n{report}\n\nwhole output:\n{text}\n\n\
             again, the errors:\n{key}\n{report}"
        );
    }

    // Each process was killed at least twice.
    let kills = read_csv(&out.join("kills.csv"))?;
    let mut killed: BTreeMap<String, usize> = BTreeMap::new();
    for k in &kills.rows {
        *killed.entry(k["process"].clone()).or_default() += 1;
    }
    for name in ["learner", "planner", "simulator"] {
        let n = killed.get(name).copied().unwrap_or(0);
        assert!(n >= 2, "{name} killed {n} times: {killed:?}\n{text}");
    }
    // Some kills land in a restarted process's start-up (files, bus services).
    let in_startup = kills.rows.iter().filter(|k| k["in_startup"] == "1").count();
    assert!(in_startup >= 1, "no kill in a start-up:\n{text}");

    let calm = out.join("undisturbed");
    let stormy = out.join("disturbed");
    // Each kill is a restart in the run directory's restart log.
    let restarted = read_csv(&stormy.join("restarts.csv"))?;
    assert_eq!(
        restarted.rows.len(),
        kills.rows.len(),
        "{:?}",
        restarted.rows
    );
    // Every transition exactly once: by (source, stage, seq) and by (episode, stage).
    let records = transitions_log::read(&stormy.join(transitions_log::LOG_FILE))?.records;
    let by_seq: BTreeSet<_> = records.iter().map(|r| (r.source, r.stage, r.seq)).collect();
    let by_stage: BTreeSet<_> = records.iter().map(|r| (r.episode, r.stage)).collect();
    assert_eq!(records.len(), 80, "20 episodes x 4 stages");
    assert_eq!(by_seq.len(), records.len(), "a (source, stage, seq) twice");
    assert_eq!(by_stage.len(), records.len(), "an (episode, stage) twice");
    let calm_records = transitions_log::read(&calm.join(transitions_log::LOG_FILE))?.records;
    assert_eq!(
        records, calm_records,
        "the transition log differs from the undisturbed run's"
    );

    let a = read_csv(&calm.join("episodes.csv"))?;
    let b = read_csv(&stormy.join("episodes.csv"))?;
    assert_same_episodes(&a, &b, "undisturbed vs disturbed");
    let restarts = b.rows.last().map(|r| num(r, "restarts")).transpose()?;
    let calm_restarts = a.rows.last().map(|r| num(r, "restarts")).transpose()?;
    assert_eq!(calm_restarts, Some(0.0));
    if restarts.unwrap_or(0.0) < 1.0 {
        bail!("the disturbed run's episodes.csv counts no restart:\n{text}");
    }

    let (ma, mb) = (
        model_files(&calm.join("models"))?,
        model_files(&stormy.join("models"))?,
    );
    assert_eq!(ma.len(), 4, "{:?}", ma.keys());
    assert!(
        ma == mb,
        "final checkpoints differ: {:?}",
        ma.keys()
            .filter(|k| ma.get(*k) != mb.get(*k))
            .collect::<Vec<_>>()
    );
    Ok(())
}
