//! The bridge binary's command line: help, the printed config, and clear errors for a bad
//! config or address, all before it touches the bus. (Also what makes `cargo test` build
//! the binary the system tests start.)

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_bridge");

fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(BIN)
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .env_remove("TASKLEVEL_BUS_PREFIX")
        .output()
        .expect("run bridge");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

#[test]
fn help_and_config_are_printed_and_bad_settings_named() {
    let (ok, help) = run(&["--help"]);
    assert!(
        ok && help.contains("--start-episode") && help.contains("Running on a robot"),
        "{help}"
    );
    let (ok, cfg) = run(&["--print-config", "--listen", "127.0.0.1:0"]);
    assert!(ok, "{cfg}");
    assert!(
        cfg.contains("listen = \"127.0.0.1:0\"") && cfg.contains("robot_timeout_s"),
        "{cfg}"
    );
    let (ok, err) = run(&["--listen", "robot-arm"]);
    assert!(!ok && err.contains("robot-arm"), "{err}");
    let dir = std::env::temp_dir().join(format!("bridge-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "listn = \"127.0.0.1:1\"\n").expect("write");
    let (ok, err) = run(&["--config", &bad.to_string_lossy()]);
    assert!(!ok && err.contains("listn"), "{err}");
    // Without a bus the bridge says so after it bound its port.
    let (ok, err) = run(&["--listen", "127.0.0.1:0"]);
    assert!(!ok && err.contains("TASKLEVEL_BUS_PREFIX"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
