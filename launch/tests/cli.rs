//! The launcher binary's command line: help of both forms, and a bad launch file or study
//! refused with the key named before any process starts.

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
            .position(|l| l.trim_start().starts_with(opt))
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
