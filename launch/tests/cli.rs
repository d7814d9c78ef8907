//! The launcher binary's command line: help, and a bad launch file refused with the key
//! named before any process starts.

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
fn a_bad_launch_file_is_refused_by_name() {
    let dir = std::env::temp_dir().join(format!("launcher-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("bad.toml");
    std::fs::write(&file, "[run]\nepisods = 3\n").expect("write");
    let out = Command::new(BIN)
        .arg(&file)
        .arg("--run-dir")
        .arg(dir.join("run"))
        .output()
        .expect("run launcher");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("episods"),
        "error does not name the key:\n{err}"
    );
    assert!(
        !dir.join("run").exists(),
        "a run directory was created for a bad file"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
