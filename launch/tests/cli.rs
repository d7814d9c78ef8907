//! The launcher binary's command line: help of both forms, and bad launch files, flags and
//! studies refused with the key named before a run directory exists or a process starts.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_launcher");

#[test]
fn help_lists_the_overrides() {
    let out = Command::new(BIN)
        .arg("--help")
        .output()
        .expect("run launcher");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for opt in [
        "--seed",
        "--episodes",
        "--model",
        "--feature-set",
        "--target",
        "--run-dir",
    ] {
        assert!(text.contains(opt), "--help lacks {opt}:\n{text}");
    }
}

#[test]
fn print_config_shows_the_launch_file_as_the_run_uses_it_and_starts_nothing() {
    let dir = std::env::temp_dir().join(format!("launcher-print-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("l.toml");
    std::fs::write(
        &file,
        "[run]\nseed = 4\nepisodes = 7\n[learner]\nnn_preset = \"fast\"\n",
    )
    .expect("write");
    let out = Command::new(BIN)
        .arg(&file)
        .args(["--seed", "9", "--print-config"])
        .current_dir(&dir)
        .output()
        .expect("run launcher");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed: toml::Table = toml::from_str(&String::from_utf8_lossy(&out.stdout)).expect("TOML");
    assert_eq!(printed["run"]["seed"].as_integer(), Some(9));
    assert_eq!(printed["run"]["episodes"].as_integer(), Some(7));
    // Run-level keys reach the process tables; the file's own keys stay.
    assert_eq!(printed["learner"]["seed"].as_integer(), Some(9));
    assert_eq!(printed["learner"]["nn_preset"].as_str(), Some("fast"));
    assert_eq!(printed["simulator"]["episodes"].as_integer(), Some(7));
    assert!(!dir.join("runs").exists(), "no run directory is created");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bad launch files and flags, each with the word its error must name. Every one is
/// refused before a run directory exists or a process starts.
const BAD_LAUNCHES: &[(&str, &str, &[&str])] = &[
    ("[run]\nepisods = 3\n", "episods", &[]),
    ("[run]\nepisodes = \"three\"\n", "episodes", &[]),
    ("[run]\nepisodes = 0\n", "episodes", &[]),
    ("[run]\ntarget = 1.5\n", "target", &[]),
    (
        "[run]\ntarget_changes = [{ from_episode = 4, target = 2.0 }]\n",
        "target_changes",
        &[],
    ),
    (
        "[run]\ntarget_changes = [{ from_episode = 4, target = 0.3 }, { from_episode = 2, target = 0.4 }]\n",
        "target_changes",
        &[],
    ),
    ("[simulator]\ntarget_changes = []\n", "target_changes", &[]),
    ("[run]\nmodel = \"gp\"\n", "model", &[]),
    ("[run]\nname = \"../escape\"\n", "name", &[]),
    ("[run]\nname = \"/tmp/absolute\"\n", "name", &[]),
    (
        "[run]\nprocesses = [\"learner\", \"planner\"]\n",
        "simulator",
        &[],
    ),
    ("[learner]\nnn_presett = \"fast\"\n", "nn_presett", &[]),
    ("[learner]\nhidden = \"wide\"\n", "hidden", &[]),
    ("[learner]\nseed = 4\n", "seed", &[]),
    (
        "[planner]\nkeep_best_within_sd = -3\n",
        "keep_best_within_sd",
        &[],
    ),
    (
        "[planner]\nrandom_starts = \"many\"\n",
        "random_starts",
        &[],
    ),
    ("[planner]\nscreeening = 64\n", "screeening", &[]),
    ("[simulator]\nparticles = \"many\"\n", "particles", &[]),
    ("[simulator]\nparticle = 100\n", "particle", &[]),
    ("[run]\n", "target", &["--target", "2"]),
    ("[run]\n", "episodes", &["--episodes=-3"]),
    // A flag's value is refused by clap, which names the flag.
    ("[run]\n", "--feature-set", &["--feature-set", "tiny"]),
    ("[run]\n", "--feature-set", &["--feature-set", "Compact"]),
    ("[run]\n", "--model", &["--model", "gp"]),
];

#[test]
fn bad_launch_files_and_flags_are_refused_by_name_before_anything_starts() {
    let dir = std::env::temp_dir().join(format!("launcher-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    for (i, (text, key, flags)) in BAD_LAUNCHES.iter().enumerate() {
        let file = dir.join(format!("bad-{i}.toml"));
        std::fs::write(&file, text).expect("write");
        let run_dir = dir.join(format!("run-{i}"));
        let out = Command::new(BIN)
            .arg(&file)
            .arg("--run-dir")
            .arg(&run_dir)
            .arg("--quiet")
            .args(*flags)
            .env("RUST_BACKTRACE", "0")
            .output()
            .expect("run launcher");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "{text:?} {flags:?} was accepted:\n{err}"
        );
        assert!(
            err.contains(key),
            "{text:?} {flags:?}: the error does not name {key}:\n{err}"
        );
        assert!(
            !run_dir.exists(),
            "{text:?} {flags:?}: a run directory was created"
        );
        assert!(
            !err.contains("restarting"),
            "{text:?} {flags:?}: a process was started:\n{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn study_help_describes_every_flag() {
    let out = Command::new(BIN)
        .args(["study", "--help"])
        .output()
        .expect("run launcher");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for opt in ["--seeds", "--episodes", "--parallel", "--out", "--quiet"] {
        let line = text
            .lines()
            // "  --out <DIR>" or, with a short form, "  -q, --quiet".
            .position(|l| l.trim_start().split(", ").any(|f| f.starts_with(opt)))
            .unwrap_or_else(|| panic!("study --help lacks {opt}:\n{text}"));
        let described = text
            .lines()
            .nth(line + 1)
            .is_some_and(|l| !l.trim().is_empty());
        assert!(described, "{opt} has no description:\n{text}");
    }
}

#[test]
fn a_bad_study_is_refused_by_name_before_any_run() {
    let dir = std::env::temp_dir().join(format!("launcher-study-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("bad.toml");
    let base = concat!(env!("CARGO_MANIFEST_DIR"), "/default.toml");
    std::fs::write(
        &file,
        format!(
            "[study]\nbase = \"{base}\"\n[[config]]\nname = \"a\"\n[config.planner]\nkapa = 1.0\n"
        ),
    )
    .expect("write");
    let out = Command::new(BIN)
        .arg("study")
        .arg(&file)
        .arg("--out")
        .arg(dir.join("report"))
        .output()
        .expect("run launcher");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("kapa") && err.contains("config \"a\""),
        "error does not name the config and key:\n{err}"
    );
    assert!(
        !dir.join("report").exists(),
        "a report directory was created for a bad study"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_multi_host_file_runs_one_hosts_part_named_by_host() {
    let file = concat!(env!("CARGO_MANIFEST_DIR"), "/two-hosts.toml");
    let run = |args: &[&str]| {
        Command::new(BIN)
            .arg(file)
            .args(args)
            .output()
            .expect("run launcher")
    };
    let out = run(&["--print-config"]);
    assert!(!out.status.success(), "no --host accepted");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("robot, trainer") && err.contains("--host"),
        "{err}"
    );
    let out = run(&["--host", "lab", "--print-config"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no [hosts.lab]"), "{err}");

    let out = run(&["--host", "trainer", "--seed", "4", "--print-config"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed: toml::Table = toml::from_str(&String::from_utf8_lossy(&out.stdout)).expect("TOML");
    assert!(printed.contains_key("learner") && printed.contains_key("planner"));
    assert!(
        !printed.contains_key("simulator"),
        "the robot's process on the trainer"
    );
    let tunnel = printed["tunnel"].as_table().expect("a tunnel table");
    let names = |key: &str| -> Vec<&str> {
        tunnel[key]
            .as_array()
            .expect(key)
            .iter()
            .filter_map(|v| v.as_str())
            .collect()
    };
    assert_eq!(names("export"), ["acks", "plans"]);
    assert_eq!(names("import"), ["transitions", "episodes"]);
    assert_eq!(tunnel["run"].as_str(), Some("two-hosts-seed4"));
    assert_eq!(names("connect"), ["tcp/robot.local:7447"]);
}
