//! `launcher compare-planners` on a small run directory built here: models trained
//! in-process by the learner library on the committed transitions of a default run,
//! configs written as the launcher writes them. Each method's simulated episode must be
//! the episode a separate simulator run of the same seed gives with the actions that
//! method chose held fixed; a run directory lacking a config or a checkpoint is refused
//! with the missing file named.

use std::path::{Path, PathBuf};
use tasklevel_launch::compare::{self, CompareArgs};
use tasklevel_learner::{Learner, LearnerConfig};
use tasklevel_msgs::{ActionVec, StateVec, Transition};
use tasklevel_planner::config::PlanMethod;
use tasklevel_process::ProcessConfig;
use tasklevel_simulator::{CollectSink, EpisodeOptions, FixedActions, SimConfig, run_episode_with};

const DATA: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/studies/data/default-seed1.transitions.log"
);

const SIMULATOR_TOML: &str = "episodes = 60\nfeature_set = \"compact\"\nparticles = 100\n\
    seed = 1\ntarget = 0.5\ntarget_changes = []\n";
/// The default launch file's planner table: exploration and the keep-best rule on, so
/// the comparison must switch them off.
const PLANNER_TOML: &str = "exploration = \"space_filling\"\nexplore_until_poured = 0.5\n\
    feature_set = \"compact\"\nkeep_best_within_sd = 1.0\nlock_step = true\nseed = 1\n";
const LEARNER_TOML: &str = "feature_set = \"compact\"\nmodel = \"nn\"\nnn_preset = \"fast\"\n\
    hidden = [8]\nmax_updates = 50\ntrain_every_sample = false\nseed = 1\n";

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("compare-planners-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn write_configs(dir: &Path) {
    for (name, text) in [
        ("simulator.toml", SIMULATOR_TOML),
        ("planner.toml", PLANNER_TOML),
        ("learner.toml", LEARNER_TOML),
    ] {
        std::fs::write(dir.join(name), text).expect("write config");
    }
}

/// A run directory with configs and checkpoints of models trained on the committed data.
fn trained_run_dir() -> PathBuf {
    let dir = scratch("run");
    write_configs(&dir);
    let config = LearnerConfig::load(&dir.join("learner.toml")).expect("learner config");
    let (mut learner, startup) = Learner::open(&dir, config).expect("open learner");
    assert_eq!(startup.records, 0);
    let records = tasklevel_learner::export::read_records(Path::new(DATA)).expect("data");
    assert_eq!(records.len(), 240, "60 episodes of 4 transitions");
    for r in &records {
        let t = Transition {
            header: r.header(),
            state: StateVec::from_slice(&r.state).expect("state fits"),
            action: ActionVec::from_slice(&r.action).expect("action fits"),
            next_state: StateVec::from_slice(&r.next_state).expect("next state fits"),
        };
        learner.ingest(&t).expect("ingest");
    }
    learner.commit().expect("commit");
    while learner.train_next().expect("train").is_some() {}
    learner.flush_checkpoints().expect("checkpoints");
    assert_eq!(learner.samples(), vec![60; 4]);
    dir
}

#[test]
fn each_method_s_episode_is_the_simulator_s_with_its_actions_fixed() {
    let dir = trained_run_dir();
    let out = dir.join("compare.csv");
    let args = CompareArgs {
        run_dir: dir.clone(),
        episodes: 2,
        first_seed: Some(5),
        methods: vec![PlanMethod::Ddp, PlanMethod::Random],
        search_budget: Some(500),
        out: Some(out.clone()),
        quiet: true,
    };
    let c = compare::run_compare(&args).expect("comparison");
    assert_eq!(c.first_seed, 5);
    let names: Vec<(&str, u64, u64)> = c
        .rows
        .iter()
        .map(|r| (r.method.name(), r.episode, r.seed))
        .collect();
    assert_eq!(
        names,
        [
            ("ddp", 0, 5),
            ("random", 0, 5),
            ("ddp", 1, 6),
            ("random", 1, 6)
        ]
    );

    // The oracle: the run's simulator config, seed 5 + k, the chosen actions fixed.
    let sim = SimConfig::parse(SIMULATOR_TOML, "simulator.toml").expect("sim config");
    for r in &c.rows {
        assert!(
            !r.exploratory(),
            "{:?} episode {} explored",
            r.method,
            r.episode
        );
        let stages: Vec<usize> = r.decisions.iter().map(|d| d.stage).collect();
        assert_eq!(stages, [0, 1], "a plan at each decision stage");
        assert!(r.predicted_j().is_finite());
        let (a0, a1) = (&r.decisions[0].action, &r.decisions[1].action);
        assert_eq!((a0.len(), a1.len()), (1, 2));
        // Stage 1 was planned again from the observed x1.
        assert_eq!(r.decisions[1].state, r.summary.states[1]);
        let mut fixed = FixedActions {
            grasp: a0[0],
            pour: [a1[0], a1[1]],
            strategy: tasklevel_task::Strategy::Tip,
            shake: [0.006, 5.0],
        };
        let cfg = SimConfig {
            seed: 5,
            ..sim.clone()
        }
        .for_episode(r.episode);
        let opts = EpisodeOptions {
            index: r.episode,
            record_dir: None,
        };
        let want = run_episode_with(
            &cfg,
            5 + r.episode,
            &opts,
            &mut fixed,
            &mut CollectSink::default(),
        )
        .expect("oracle episode");
        assert_eq!(
            (want.record.ret, want.record.poured, want.record.spilled),
            (
                r.summary.record.ret,
                r.summary.record.poured,
                r.summary.record.spilled
            ),
            "{:?} episode {}",
            r.method,
            r.episode
        );
        assert!(
            want.deterministic_eq(&r.summary),
            "{:?} episode {}",
            r.method,
            r.episode
        );
        assert_eq!(r.abs_error(), (want.record.poured - 0.5).abs());
    }

    let csv = std::fs::read_to_string(&out).expect("csv written");
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 1 + 4, "{csv}");
    assert!(
        lines[0].starts_with("method,episode,seed,target,"),
        "{}",
        lines[0]
    );
    let width = lines[0].split(',').count();
    assert!(lines.iter().all(|l| l.split(',').count() == width), "{csv}");
    let methods: Vec<&str> = lines[1..]
        .iter()
        .map(|l| l.split(',').next().unwrap_or(""))
        .collect();
    assert_eq!(methods, ["ddp", "random", "ddp", "random"]);
    let table = c.table();
    assert_eq!(table.lines().count(), 3, "{table}");
    assert!(table.contains("ddp") && table.contains("random"), "{table}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_dir_without_configs_or_checkpoints_is_refused_naming_the_file() {
    let dir = scratch("bad");
    let opts = compare::CompareOptions {
        episodes: 1,
        first_seed: None,
        methods: vec![tasklevel_planner::config::PlanMethod::Ddp],
        search_budget: None,
        progress: false,
    };
    let err = |dir: &Path| {
        compare::compare(dir, &opts)
            .map(drop)
            .expect_err("refused")
            .to_string()
    };
    let e = err(&dir.join("absent"));
    assert!(e.contains("does not exist"), "{e}");
    let e = err(&dir);
    assert!(e.contains("simulator.toml"), "{e}");
    write_configs(&dir);
    std::fs::remove_file(dir.join("learner.toml")).expect("rm");
    let e = err(&dir);
    assert!(e.contains("learner.toml"), "{e}");
    write_configs(&dir);
    let e = err(&dir);
    assert!(e.contains("stage-0.model"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
