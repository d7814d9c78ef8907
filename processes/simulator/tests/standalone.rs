//! Runs the real `simulator` binary: standalone episodes, the bus-mode error path, the
//! default config, and record + render.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_simulator");

/// Runs the binary with a deadline (kills it when exceeded).
fn run(args: &[&str], deadline: Duration) -> Output {
    let mut child = Command::new(BIN)
        .args(args)
        .env_remove("RUST_LOG")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        if start.elapsed() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "simulator {args:?} exceeded {deadline:?}; stderr: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("simulator-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn standalone_three_episodes() {
    let out = run(
        &[
            "--standalone",
            "--episodes",
            "3",
            "--particles",
            "100",
            "--seed",
            "5",
        ],
        Duration::from_secs(120),
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout {stdout}\nstderr {stderr}");
    for k in 0..3 {
        for n in 0..5 {
            assert!(
                stdout.contains(&format!("episode {k} x{n} = [")),
                "missing x{n} of episode {k}:\n{stdout}"
            );
        }
        let line = stdout
            .lines()
            .find(|l| l.starts_with(&format!("episode {k} summary:")))
            .unwrap_or_else(|| panic!("no summary of episode {k}:\n{stdout}"));
        assert!(line.contains("conserved true"), "{line}");
        assert!(line.contains("return "), "{line}");
    }
    // One info line per episode on stderr.
    assert_eq!(
        stderr
            .lines()
            .filter(|l| l.contains("episode") && l.contains("INFO"))
            .count(),
        3,
        "{stderr}"
    );
    // Quiet: nothing on stdout, no info lines.
    let out = run(
        &[
            "--standalone",
            "--episodes",
            "1",
            "--particles",
            "100",
            "--quiet",
        ],
        Duration::from_secs(60),
    );
    assert!(out.status.success());
    assert!(out.stdout.is_empty());
    assert!(!String::from_utf8_lossy(&out.stderr).contains("INFO"));
}

/// Bus mode (the default) is tested by the system tests in `tests/`; here only its
/// argument check, which needs no bus.
#[test]
fn record_needs_standalone() {
    let out = run(
        &["--episodes", "1", "--record", "/nonexistent"],
        Duration::from_secs(30),
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--standalone"));
}

#[test]
fn bad_config_fails_and_print_config_round_trips() {
    let dir = tmp("cfg");
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "particels = 3\n").unwrap();
    let out = run(
        &["--standalone", "--config", bad.to_str().unwrap()],
        Duration::from_secs(30),
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown field"));
    // print-config output is a valid config file.
    let out = run(&["print-config"], Duration::from_secs(30));
    assert!(out.status.success());
    let good = dir.join("good.toml");
    std::fs::write(&good, &out.stdout).unwrap();
    let out = run(
        &[
            "--standalone",
            "--config",
            good.to_str().unwrap(),
            "--particles",
            "100",
            "--episodes",
            "1",
            "--actions",
            "0.5,0.0,0.11",
            "--feature-set",
            "redundant",
            "-q",
        ],
        Duration::from_secs(60),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn record_and_render() {
    let rec = tmp("rec");
    let png = tmp("png");
    let out = run(
        &[
            "--standalone",
            "--episodes",
            "1",
            "--particles",
            "100",
            "--actions",
            "0.5,0.0,0.11",
            "--record",
            rec.to_str().unwrap(),
            "-q",
        ],
        Duration::from_secs(60),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ep = rec.join("episode_0000");
    assert!(ep.join("scene.toml").exists() && ep.join("frames.bin").exists());
    let out = run(
        &[
            "render",
            "--record",
            ep.to_str().unwrap(),
            "--out",
            png.to_str().unwrap(),
            "--frames",
            "4",
        ],
        Duration::from_secs(60),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in ["frame_00.png", "frame_03.png", "pour.png"] {
        let bytes = std::fs::read(png.join(f)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{f}");
        assert!(bytes.len() > 1000, "{f}");
    }
}
