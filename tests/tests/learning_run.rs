//! End-to-end: the launcher starts learner, planner and simulator as separate processes
//! on one bus; short lock-step runs (100 spheres, small nets) must complete, keep every
//! transition exactly once, plan with models of the requested versions and be
//! reproducible from the seed; a free-running run of two simulators keeps every
//! transition of both exactly once and the planner serves both.

use anyhow::{Context, Result};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tasklevel_learner::transitions_log;
use tasklevel_system_tests::{Harness, assert_same_episodes, fields, num, read_csv, run_launcher};

fn launch_file(dir: &Path, episodes: u64, seed: u64) -> Result<PathBuf> {
    launch_file_with(dir, episodes, seed, "")
}

/// The short run's launch file with `run_keys` (lines of `[run]`) added.
fn launch_file_with(dir: &Path, episodes: u64, seed: u64, run_keys: &str) -> Result<PathBuf> {
    let path = dir.join(format!("short-{seed}-{episodes}.toml"));
    std::fs::write(
        &path,
        format!(
            "[run]\nname = \"short\"\nruns_dir = \"{}\"\nseed = {seed}\nepisodes = {episodes}\n\
             max_restarts = 0\n{run_keys}\n[simulator]\nparticles = 100\n\n[learner]\nnn_preset = \"fast\"\nerror_targets = \"cross_validated\"\nerror_neg_weight = 1.0\nlinear_ridge = 1.0\ndisagreement = 0.1\n\n\
             [planner]\nrandom_starts = 8\nscreening = 64\nrefine_levels = 0\nmax_iterations = 40\n\
             exploration = \"space_filling\"\nexplore_until_poured = 0.5\n",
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

/// Tipping and shaking on the bus: the planner explores the strategy it cannot predict
/// yet, the simulator carries out what it is asked after the move, the learner keeps a
/// model of each flow control and trains the one flow-to-amounts model on both.
#[test]
fn both_strategies_run_on_the_bus_and_share_one_amounts_model() -> Result<()> {
    let h = Harness::new("strategies", Duration::from_secs(420))?;
    let episodes = 10;
    let file = launch_file_with(&h.dir, episodes, 3, "strategies = [\"tip\", \"shake\"]\n")?;
    let run_dir = h.dir.join("run");
    run_launcher(&h, &file, &run_dir)?;
    let csv = read_csv(&run_dir.join("episodes.csv"))?;
    assert_eq!(csv.rows.len() as u64, episodes);
    let bounds = tasklevel_task::ActionBounds::default();
    let (mut tips, mut shakes) = (0usize, 0usize);
    for (e, row) in csv.rows.iter().enumerate() {
        assert_eq!(row["particles_conserved"], "1", "episode {e}");
        // Lock-step: the first plan used models of every sample sent before it, by
        // sub-process id (tipping's flow control 2, shaking's 4, amounts 3 from both).
        let want = format!("{e};{e};{tips};{e};{shakes}");
        assert_eq!(row["model_versions"], want, "episode {e}");
        let shake = [num(row, "shake_amplitude")?, num(row, "shake_frequency")?];
        match row["strategy"].as_str() {
            "tip" => {
                tips += 1;
                assert!(shake.iter().all(|v| v.is_nan()), "episode {e}: {shake:?}");
            }
            "shake" => {
                shakes += 1;
                for (v, [lo, hi]) in shake
                    .iter()
                    .zip([bounds.shake_amplitude, bounds.shake_frequency])
                {
                    assert!((lo..=hi).contains(v), "episode {e}: shake {shake:?}");
                }
            }
            other => panic!("episode {e}: strategy {other:?}"),
        }
        if row["exploratory"] == "0" {
            let both = [
                num(row, "predicted_return_tip")?,
                num(row, "predicted_return_shake")?,
            ];
            assert!(both.iter().all(|v| v.is_finite()), "episode {e}: {both:?}");
        }
    }
    assert!(
        tips > 0 && shakes > 0,
        "{tips} tipping and {shakes} shaking episodes"
    );
    let counts = tasklevel_system_tests::replay_counts(&h, &run_dir, "replay")?;
    assert_eq!(
        counts,
        vec![episodes, episodes, tips as u64, episodes, shakes as u64],
        "samples per sub-process in the log"
    );
    assert!(run_dir.join("models").join("stage-4.model").is_file());

    // A robot that only shakes reuses that run's data: grasp, move and amounts, and
    // shaking's flow model also from the tipped episodes. Every model is there before
    // the first plan, so episode 0 is planned, and the run is the same run twice.
    let reuse = h.dir.join("reuse.toml");
    let text = std::fs::read_to_string(&file)?
        .replace("explore_until_poured = 0.5\n", "")
        .replace("name = \"short\"", "name = \"reuse\"")
        .replace("episodes = 10", "episodes = 2")
        .replace("strategies = [\"tip\", \"shake\"]", "strategies = [\"shake\"]")
        .replace(
            "[learner]\n",
            &format!(
                "[learner]\nprior = {{ log = \"{}\", stages = [0, 1, 3, 4], shake_from_tip = true }}\n",
                run_dir.display()
            ),
        );
    std::fs::write(&reuse, text)?;
    let ca = run_twice_the_same(&h, &reuse, "reuse", 2)?;
    assert_eq!(ca.rows[0]["exploratory"], "0", "{:?}", ca.rows[0]);
    assert_eq!(ca.rows[0]["strategy"], "shake");
    assert_eq!(
        ca.rows[0]["model_versions"], "0;0;0;0;0",
        "no sample of this run yet"
    );
    Ok(())
}

/// Runs launch file `file` twice (run dirs `<name>-a`, `<name>-b`), checks that both
/// gave the same `episodes` episodes, and returns the first's episodes.csv.
fn run_twice_the_same(
    h: &Harness,
    file: &Path,
    name: &str,
    episodes: usize,
) -> Result<tasklevel_system_tests::Csv> {
    let (a, b) = (
        h.dir.join(format!("{name}-a")),
        h.dir.join(format!("{name}-b")),
    );
    run_launcher(h, file, &a)?;
    run_launcher(h, file, &b)?;
    let (ca, cb) = (
        read_csv(&a.join("episodes.csv"))?,
        read_csv(&b.join("episodes.csv"))?,
    );
    assert_eq!(ca.rows.len(), episodes);
    assert_same_episodes(&ca, &cb, &format!("two runs of {}", file.display()));
    Ok(ca)
}

#[test]
fn the_same_seed_gives_the_same_episodes() -> Result<()> {
    let h = Harness::new("det", Duration::from_secs(420))?;
    let file = launch_file(&h.dir, 5, 9)?;
    run_twice_the_same(&h, &file, "det", 5)?;
    Ok(())
}

#[test]
fn two_free_running_simulators_feed_one_learner_and_planner() -> Result<()> {
    let h = Harness::new("free", Duration::from_secs(420))?;
    let per_source = 4u64;
    let file = launch_file_with(
        &h.dir,
        2 * per_source,
        5,
        "simulators = 2\nlock_step = false\n",
    )?;
    let run_dir = h.dir.join("run-k2");
    run_launcher(&h, &file, &run_dir)?;

    // Both simulators' episodes completed, each source's in its order, particles kept.
    let csv = read_csv(&run_dir.join("episodes.csv"))?;
    let mut episodes: BTreeMap<u32, Vec<u64>> = BTreeMap::new();
    for row in &csv.rows {
        assert_eq!(row["particles_conserved"], "1", "{row:?}");
        episodes
            .entry(num(row, "source")? as u32)
            .or_default()
            .push(num(row, "episode")? as u64);
    }
    let want: Vec<u64> = (0..per_source).collect();
    assert_eq!(
        episodes,
        BTreeMap::from([(1, want.clone()), (2, want.clone())]),
        "episodes by source"
    );
    // The two sources ran other episodes (their seeds, and so their requests' seeds,
    // differ).
    let grasps = |s: &str| -> Vec<&String> {
        csv.rows
            .iter()
            .filter(|r| r["source"] == s)
            .map(|r| &r["grasp_ratio"])
            .collect()
    };
    assert_ne!(grasps("1"), grasps("2"), "both sources grasped alike");

    // Every transition of both sources is in the log exactly once.
    let records = transitions_log::read(&run_dir.join(transitions_log::LOG_FILE))?.records;
    let by_stage: BTreeSet<_> = records
        .iter()
        .map(|r| (r.source, r.episode, r.stage))
        .collect();
    let by_seq: BTreeSet<_> = records.iter().map(|r| (r.source, r.stage, r.seq)).collect();
    assert_eq!(
        records.len() as u64,
        2 * per_source * 4,
        "2 sources x episodes x 4 stages"
    );
    assert_eq!(
        by_stage.len(),
        records.len(),
        "a (source, episode, stage) twice"
    );
    assert_eq!(by_seq.len(), records.len(), "a (source, stage, seq) twice");
    let want: BTreeSet<_> = [1u32, 2]
        .into_iter()
        .flat_map(|s| (0..per_source).flat_map(move |e| (0..4u32).map(move |n| (s, e, n))))
        .collect();
    assert_eq!(by_stage, want);

    // The planner answered every decision stage of both sources (grasp and pour of
    // each episode), and never in lock-step.
    let log =
        std::fs::read_to_string(run_dir.join("logs/planner.log")).context("the planner's log")?;
    let mut served: BTreeMap<String, BTreeSet<(String, String)>> = BTreeMap::new();
    for line in log.lines().filter(|l| l.contains(" plan ")) {
        let f = fields(line);
        if let (Some(s), Some(e), Some(n)) = (f.get("source"), f.get("episode"), f.get("stage")) {
            served
                .entry(s.clone())
                .or_default()
                .insert((e.clone(), n.clone()));
        }
    }
    assert_eq!(served.keys().collect::<Vec<_>>(), ["1", "2"], "{log}");
    for (s, plans) in &served {
        assert_eq!(plans.len() as u64, 2 * per_source, "source {s}: {plans:?}");
    }
    assert!(
        !log.contains("lock-step wait timed out"),
        "a free-running request waited: {log}"
    );
    // ... and remembers every episode of both (their episode numbers overlap).
    let journal = std::fs::read_to_string(run_dir.join(tasklevel_planner::memory::MEMORY_FILE))?;
    let mut remembered = BTreeSet::new();
    for line in journal.lines() {
        let e: tasklevel_planner::memory::PastEpisode = serde_json::from_str(line)?;
        remembered.insert((e.source, e.episode));
    }
    assert_eq!(remembered.len() as u64, 2 * per_source, "{journal}");
    Ok(())
}
