//! The planner binary's command line: help, `--print-config`, and a bad config refused
//! with the key named.

use std::process::Command;
use tasklevel_planner::config::PlannerConfig;
use tasklevel_process::ProcessConfig;

const BIN: &str = env!("CARGO_BIN_EXE_planner");

#[test]
fn an_unknown_config_key_is_refused_by_name() {
    let dir = std::env::temp_dir().join(format!("planner-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("bad.toml");
    std::fs::write(&file, "random_stars = 4\n").expect("write");
    let out = Command::new(BIN)
        .arg("--config")
        .arg(&file)
        .env("TASKLEVEL_BUS_PREFIX", "tlclitest_")
        .output()
        .expect("run planner");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("random_stars"),
        "error does not name the key:\n{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn help_lists_the_config_keys_with_their_defaults() {
    let out = Command::new(BIN)
        .arg("--help")
        .output()
        .expect("run planner");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for want in [
        "--config",
        "--run-dir",
        "--lock-step",
        "-q, --quiet",
        "--print-config",
        "lock_step_timeout_ms = 120000",
        "screening = 4096",
        "bounds.pour_x = [-0.15, 0.15]",
    ] {
        assert!(text.contains(want), "--help lacks {want:?}:\n{text}");
    }
}

/// Runs `planner --print-config` with `args` and parses what it prints.
fn print_config(args: &[&std::ffi::OsStr]) -> PlannerConfig {
    let out = Command::new(BIN)
        .args(args)
        .arg("--print-config")
        .env_remove("TASKLEVEL_BUS_PREFIX")
        .output()
        .expect("run planner");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).expect("UTF-8");
    toml::from_str(&text).unwrap_or_else(|e| panic!("not a planner config: {e}\n{text}"))
}

#[test]
fn print_config_reads_back_to_the_defaults() {
    assert_eq!(print_config(&[]), PlannerConfig::default());
    // The same text through the file loader (which also validates).
    let dir = std::env::temp_dir().join(format!("planner-print-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("printed.toml");
    std::fs::write(&file, PlannerConfig::default().to_toml()).expect("write");
    let printed = print_config(&["--config".as_ref(), file.as_os_str()]);
    assert_eq!(PlannerConfig::load(&file).expect("load"), printed);
    assert_eq!(printed, PlannerConfig::default());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn print_config_applies_the_file_then_the_flags() {
    let dir = std::env::temp_dir().join(format!("planner-layers-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("planner.toml");
    std::fs::write(
        &file,
        "lock_step = false\nkappa = 0.5\n[bounds]\npour_z = [0.0, 0.1]\n",
    )
    .expect("write");
    let c = print_config(&["--config".as_ref(), file.as_os_str()]);
    assert!(!c.lock_step);
    let c = print_config(&[
        "--config".as_ref(),
        file.as_os_str(),
        "--lock-step".as_ref(),
        "true".as_ref(),
    ]);
    let mut want = PlannerConfig {
        kappa: 0.5,
        ..PlannerConfig::default()
    };
    want.bounds.pour_z = [0.0, 0.1];
    assert_eq!(c, want);
    let _ = std::fs::remove_dir_all(&dir);
}
