//! End-to-end: the launcher starts learner, planner and simulator as separate processes
//! on one bus; short lock-step runs (100 spheres, small nets) must complete, keep every
//! transition exactly once, plan with models of the requested versions and be
//! reproducible from the seed.

use anyhow::Result;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tasklevel_system_tests::{Harness, assert_same_episodes, num, read_csv, run_launcher};

fn launch_file(dir: &Path, episodes: u64, seed: u64) -> Result<PathBuf> {
    let path = dir.join(format!("short-{seed}-{episodes}.toml"));
    std::fs::write(
        &path,
        format!(
            "[run]\nname = \"short\"\nruns_dir = \"{}\"\nseed = {seed}\nepisodes = {episodes}\n\
             max_restarts = 0\n\n[simulator]\nparticles = 100\n\n[learner]\nnn_preset = \"fast\"\nerror_targets = \"cross_validated\"\nerror_neg_weight = 1.0\nlinear_ridge = 1.0\ndisagreement = 0.1\n\n\
             [planner]\nrandom_starts = 8\nscreening = 64\nrefine_levels = 0\nmax_iterations = 40\n\
             exploration = \"space_filling\"\nexplore_until_return = -5.0\n",
            dir.join("runs").display()
        ),
    )?;
    Ok(path)
}

#[test]
fn short_lock_step_run_completes_and_keeps_every_transition() -> Result<()> {
    let h = Harness::new("run", Duration::from_secs(420))?;
    let episodes = 16;
    let file = launch_file(&h.dir, episodes, 5)?;
    let run_dir = h.dir.join("run-a");
    run_launcher(&h, &file, &run_dir)?;

    let csv = read_csv(&run_dir.join("episodes.csv"))?;
    assert_eq!(csv.rows.len() as u64, episodes, "one row per episode");
    for f in [
        "learning_curve.png",
        "learning_curve.svg",
        "transitions.log",
        "launch.toml",
    ] {
        assert!(
            run_dir.join(f).is_file(),
            "{f} missing in the run directory"
        );
    }
    for (e, row) in csv.rows.iter().enumerate() {
        assert_eq!(num(row, "episode")? as usize, e);
        assert_eq!(row["particles_conserved"], "1", "episode {e}");
        // Lock-step: the first plan of episode e used models trained on exactly the e
        // transitions of each stage sent before it.
        let want = vec![e.to_string(); 4].join(";");
        assert_eq!(
            row["model_versions"], want,
            "episode {e} planned with other models"
        );
        // The exploration rule of the launch file: explore while a model has fewer
        // than 3 samples, and then until some episode returned at least -5.
        let exploratory = num(row, "exploratory")? as u32;
        let success_before = csv.rows[..e]
            .iter()
            .map(|r| num(r, "return"))
            .collect::<Result<Vec<_>>>()?
            .iter()
            .any(|r| *r >= -5.0);
        if e < 3 || !success_before {
            assert_eq!(
                exploratory, 0b11,
                "episode {e} should explore (fewer than 3 samples or no success yet)"
            );
        } else {
            assert_eq!(exploratory, 0, "episode {e} should be planned");
        }
    }
    assert!(
        csv.rows.iter().any(|r| r["exploratory"] == "0"),
        "no episode was planned"
    );

    // Every transition is in the learner's log exactly once.
    let counts = tasklevel_system_tests::replay_counts(&h, &run_dir, "replay")?;
    assert_eq!(counts, vec![episodes; 4], "samples per stage in the log");

    // Planned episodes carry the planner's prediction and stay in the action bounds.
    // (How well a run learns is measured by studies over seeds, `launcher study`, not
    // by one 16-episode run of 100 spheres: its outcome flips with any change.)
    let bounds = tasklevel_task::ActionBounds::default();
    for (e, row) in csv.rows.iter().enumerate() {
        let predicted = num(row, "predicted_return")?;
        if row["exploratory"] == "0" {
            assert!(
                predicted.is_finite() && predicted <= 0.0,
                "episode {e}: predicted return {predicted}"
            );
        }
        for (col, [lo, hi]) in [
            ("grasp_ratio", bounds.grasp),
            ("pour_x", bounds.pour_x),
            ("pour_z", bounds.pour_z),
        ] {
            let v = num(row, col)?;
            assert!(
                (lo..=hi).contains(&v),
                "episode {e}: {col} {v} outside [{lo}, {hi}]"
            );
        }
    }
    Ok(())
}

#[test]
fn the_same_seed_gives_the_same_episodes() -> Result<()> {
    let h = Harness::new("det", Duration::from_secs(420))?;
    let file = launch_file(&h.dir, 5, 9)?;
    let a = h.dir.join("a");
    let b = h.dir.join("b");
    run_launcher(&h, &file, &a)?;
    run_launcher(&h, &file, &b)?;
    let (ca, cb) = (
        read_csv(&a.join("episodes.csv"))?,
        read_csv(&b.join("episodes.csv"))?,
    );
    assert_eq!(ca.rows.len(), 5);
    assert_same_episodes(&ca, &cb, "two runs of one seed");
    Ok(())
}
