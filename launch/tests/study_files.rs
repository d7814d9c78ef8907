//! Study files: every `tests/studies/valid-*.toml` resolves, every `invalid-*.toml` is
//! refused with an error naming what its `# error:` lines say; merging and overrides; the
//! shipped studies in `launch/studies/` resolve to what their comments promise.

use std::path::{Path, PathBuf};
use tasklevel_launch::study::spec::{SettingsOverride, Study};
use tasklevel_learner::ModelChoice;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/studies")
}

fn fixture_files(prefix: &str) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(fixtures())
        .expect("fixture dir")
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with(prefix))
        })
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no {prefix}*.toml fixtures");
    files
}

fn load(name: &str, over: &SettingsOverride) -> Study {
    Study::load(&fixtures().join(name), over).unwrap_or_else(|e| panic!("{name}: {e:#}"))
}

fn table<'a>(study: &'a Study, config: &str, process: &str) -> &'a toml::Table {
    let c = study
        .configs
        .iter()
        .find(|c| c.spec.name == config)
        .unwrap_or_else(|| panic!("no config {config}"));
    c.launch
        .raw
        .get(process)
        .unwrap_or_else(|| panic!("{config} has no [{process}]"))
}

#[test]
fn every_valid_fixture_resolves() {
    for f in fixture_files("valid-") {
        let s = Study::load(&f, &SettingsOverride::default())
            .unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        assert!(!s.configs.is_empty());
        assert!(s.settings.base.is_absolute());
    }
}

#[test]
fn every_invalid_fixture_is_refused_naming_the_culprit() {
    for f in fixture_files("invalid-") {
        let text = std::fs::read_to_string(&f).expect("read");
        let needles: Vec<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix("# error: "))
            .collect();
        assert!(
            !needles.is_empty(),
            "{} has no `# error:` line",
            f.display()
        );
        let err = match Study::load(&f, &SettingsOverride::default()) {
            Ok(_) => panic!("{} was accepted", f.display()),
            Err(e) => format!("{e:#}"),
        };
        let name = f.file_name().expect("name").to_string_lossy().into_owned();
        assert!(
            err.contains(&name),
            "{name}: the error does not name the file: {err}"
        );
        for n in needles {
            assert!(err.contains(n), "{name}: the error lacks {n:?}: {err}");
        }
    }
}

#[test]
fn defaults_fill_in_what_a_minimal_study_leaves_out() {
    let s = load("valid-minimal.toml", &SettingsOverride::default());
    assert_eq!(
        s.settings.name, "valid-minimal",
        "the name defaults to the file stem"
    );
    assert_eq!(s.settings.seeds, vec![1, 2, 3]);
    assert_eq!(s.settings.parallel, 2);
    assert_eq!(s.episodes(), 7, "episodes default to the base file's");
    assert_eq!(s.settings.out_dir, Path::new("studies"));
    assert_eq!(s.runs(), vec![(0, 1), (0, 2), (0, 3)]);
    let c = &s.configs[0];
    assert_eq!(c.launch.run.name, "valid-minimal-only");
    assert_eq!(c.launch.run.model, ModelChoice::Nn);
    assert_eq!(
        table(&s, "only", "simulator")["particles"].as_integer(),
        Some(250)
    );
}

#[test]
fn config_tables_merge_over_study_tables_over_the_base() {
    let s = load("valid-merge.toml", &SettingsOverride::default());
    assert_eq!((s.settings.name.as_str(), s.episodes()), ("merge", 3));
    let lwr = &s.configs[0].launch;
    assert_eq!((lwr.run.model, lwr.run.target), (ModelChoice::Lwr, 0.3));
    assert_eq!(
        lwr.run.episodes, 3,
        "the study's episodes go into the launch file"
    );
    let planner = table(&s, "cautious-lwr", "planner");
    assert_eq!(planner["kappa"].as_float(), Some(-1.0), "config over study");
    assert_eq!(
        planner["random_starts"].as_integer(),
        Some(8),
        "base key kept"
    );
    let sim = table(&s, "cautious-lwr", "simulator");
    assert_eq!(sim["particles"].as_integer(), Some(100), "study over base");
    let scene = sim["scene"].as_table().expect("scene");
    assert_eq!(
        scene["tip_speed"].as_float(),
        Some(0.5),
        "nested: study over base"
    );
    assert_eq!(
        scene["receiver_mass"].as_float(),
        Some(3.0),
        "nested: config"
    );
    let plain = &s.configs[1].launch;
    assert_eq!(plain.run.model, ModelChoice::Nn);
    assert_eq!(table(&s, "plain", "planner")["kappa"].as_float(), Some(0.5));
    let scene = table(&s, "plain", "simulator")["scene"]
        .as_table()
        .expect("scene");
    assert_eq!(
        scene["receiver_mass"].as_float(),
        Some(2.0),
        "nested base key kept"
    );
    assert_eq!(s.runs(), vec![(0, 4), (0, 5), (1, 4), (1, 5)]);
}

#[test]
fn command_line_values_override_the_study_table() {
    let over = SettingsOverride {
        seeds: Some(vec![9]),
        episodes: Some(2),
        parallel: Some(3),
    };
    let s = load("valid-merge.toml", &over);
    assert_eq!(s.settings.seeds, vec![9]);
    assert_eq!((s.episodes(), s.settings.parallel), (2, 3));
    assert_eq!(s.configs[0].launch.run.episodes, 2);
    let bad = SettingsOverride {
        seeds: Some(vec![]),
        ..SettingsOverride::default()
    };
    let err = format!(
        "{:#}",
        Study::load(&fixtures().join("valid-merge.toml"), &bad).expect_err("no seeds")
    );
    assert!(err.contains("seeds is empty"), "{err}");
}

#[test]
fn the_resolved_study_reads_back_the_same() {
    let s = load("valid-merge.toml", &SettingsOverride::default());
    let dir = std::env::temp_dir().join(format!("study-files-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("study.toml");
    std::fs::write(&path, s.to_toml().expect("toml")).expect("write");
    let again = Study::load(&path, &SettingsOverride::default()).expect("reads back");
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(again.settings, s.settings);
    assert_eq!(again.common, s.common);
    let launch = |s: &Study| {
        s.configs
            .iter()
            .map(|c| c.launch_text.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(launch(&again), launch(&s));
}

fn shipped(name: &str) -> Study {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("studies")
        .join(format!("{name}.toml"));
    Study::load(&path, &SettingsOverride::default()).unwrap_or_else(|e| panic!("{name}: {e:#}"))
}

#[test]
fn the_baseline_study_compares_nn_lwr_and_random_actions() {
    let s = shipped("baseline");
    let names: Vec<&str> = s.configs.iter().map(|c| c.spec.name.as_str()).collect();
    assert_eq!(names, ["nn", "lwr", "random"]);
    assert_eq!(s.settings.seeds, vec![1, 2, 3, 4, 5]);
    assert_eq!(s.episodes(), 60);
    assert!(s.settings.base.ends_with("launch/default.toml"));
    assert_eq!(s.configs[0].launch.run.model, ModelChoice::Nn);
    assert_eq!(s.configs[1].launch.run.model, ModelChoice::Lwr);
    let random = table(&s, "random", "planner");
    assert_eq!(random["min_samples"].as_integer(), Some(1_000_000_000));
    for c in ["nn", "lwr"] {
        let planner = s.configs.iter().find(|x| x.spec.name == c).expect("config");
        assert!(
            !planner
                .launch
                .raw
                .get("planner")
                .is_some_and(|p| p.contains_key("min_samples")),
            "{c} must plan once models are predictable"
        );
    }
}

#[test]
fn the_smoke_study_is_small() {
    let s = shipped("smoke");
    let names: Vec<&str> = s.configs.iter().map(|c| c.spec.name.as_str()).collect();
    assert_eq!(names, ["nn", "lwr"]);
    assert_eq!((s.settings.seeds.len(), s.episodes()), (2, 4));
    for c in ["nn", "lwr"] {
        assert_eq!(
            table(&s, c, "simulator")["particles"].as_integer(),
            Some(100)
        );
    }
}

#[test]
fn every_shipped_study_resolves() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("studies");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .expect("launch/studies")
        .filter_map(|e| {
            let p = e.ok()?.path();
            (p.extension()? == "toml").then_some(())?;
            p.file_stem()?.to_str().map(String::from)
        })
        .collect();
    names.sort();
    assert!(names.len() >= 8, "{names:?}");
    for name in &names {
        let s = shipped(name);
        assert!(!s.configs.is_empty(), "{name}");
    }
}

#[test]
fn the_exploration_study_s_paper_config_explores_as_the_paper() {
    let s = shipped("exploration");
    let p = table(&s, "nn-paper", "planner");
    assert_eq!(p["exploration"].as_str(), Some("uniform"));
    assert_eq!(p["max_exploration_episodes"].as_integer(), Some(0));
}

#[test]
fn the_reward_change_study_switches_at_40_and_measures_the_10_after() {
    let s = shipped("reward-change");
    let names: Vec<&str> = s.configs.iter().map(|c| c.spec.name.as_str()).collect();
    assert_eq!(
        names,
        ["switch-0.3", "switch-0.7", "scratch-0.3", "scratch-0.7"]
    );
    assert_eq!((s.episodes(), s.last()), (50, 10));
    for (name, first, then) in [
        ("switch-0.3", 0.5, Some(0.3)),
        ("switch-0.7", 0.5, Some(0.7)),
        ("scratch-0.3", 0.3, None),
        ("scratch-0.7", 0.7, None),
    ] {
        let run = &s
            .configs
            .iter()
            .find(|c| c.spec.name == name)
            .expect(name)
            .launch
            .run;
        assert_eq!(run.target, first, "{name}");
        let change = run
            .target_changes
            .first()
            .map(|c| (c.from_episode, c.target));
        assert_eq!(change, then.map(|t| (40, t)), "{name}");
    }
}

#[test]
fn the_model_reuse_study_starts_the_flow_stages_from_the_shipped_run() {
    let s = shipped("model-reuse");
    let names: Vec<&str> = s.configs.iter().map(|c| c.spec.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "scratch",
            "reuse-amounts",
            "reuse-flow",
            "reuse-amounts-broad",
            "reuse-flow-broad"
        ]
    );
    for c in &names {
        let scene = table(&s, c, "simulator")["scene"]
            .as_table()
            .expect("scene");
        let range: Vec<f64> = scene["grasp_range"]
            .as_array()
            .expect("grasp_range")
            .iter()
            .filter_map(toml::Value::as_float)
            .collect();
        assert_eq!(range, [0.03, 0.07], "{c}: the other gripper");
    }
    assert!(!table(&s, "scratch", "learner").contains_key("prior"));
    for (c, want, data) in [
        ("reuse-amounts", vec![3], "default-seed1"),
        ("reuse-flow", vec![2, 3], "default-seed1"),
        ("reuse-amounts-broad", vec![3], "random-seed1"),
        ("reuse-flow-broad", vec![2, 3], "random-seed1"),
    ] {
        let prior = table(&s, c, "learner")["prior"].as_table().expect("prior");
        let log = Path::new(prior["log"].as_str().expect("log"));
        assert!(log.is_absolute() && log.is_file(), "{}", log.display());
        assert!(
            log.ends_with(format!("launch/studies/data/{data}.transitions.log")),
            "{c}: {}",
            log.display()
        );
        let stages: Vec<i64> = prior["stages"]
            .as_array()
            .expect("stages")
            .iter()
            .filter_map(toml::Value::as_integer)
            .collect();
        assert_eq!(stages, want, "{c}");
    }
}
