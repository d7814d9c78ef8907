//! The planner binary's command line: help, and a bad config refused with the key named.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_planner");

#[test]
fn help_lists_the_options() {
    let out = Command::new(BIN)
        .arg("--help")
        .output()
        .expect("run planner");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for opt in ["--config", "--run-dir", "--lock-step", "--quiet"] {
        assert!(text.contains(opt), "--help lacks {opt}:\n{text}");
    }
}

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
