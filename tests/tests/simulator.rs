//! The simulator as a process on the bus: against a stub planner (bus-probe answering
//! with the centre of the action bounds) and a transition receiver, two episodes run
//! and every transition arrives once, in order, with the lock-step sample counts.

use anyhow::Result;
use std::time::Duration;
use tasklevel_system_tests::{Harness, field_u64, fields};

#[test]
fn simulator_against_a_stub_planner_delivers_every_transition() -> Result<()> {
    let h = Harness::new("simbus", Duration::from_secs(240))?;
    let config = h.dir.join("sim.toml");
    std::fs::write(&config, "particles = 100\nepisodes = 2\nseed = 3\n")?;
    let config = config.to_string_lossy().to_string();
    let mut rx = h.spawn(
        "bus-probe",
        &["receive", "--expect", "8", "--timeout-s", "200"],
    )?;
    rx.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    let mut planner = h.spawn(
        "bus-probe",
        &["serve-plans", "--count", "4", "--fill-actions"],
    )?;
    planner.expect_line(Duration::from_secs(20), |l| l == "ready")?;
    let mut sim = h.spawn(
        "simulator",
        &["--config", &config, "--run-dir", &h.dir.to_string_lossy()],
    )?;

    let rx_summary = rx
        .expect_line(Duration::from_secs(200), |l| l.starts_with("summary"))?
        .text;
    let status = sim.wait_exit(Duration::from_secs(60))?;
    assert!(status.success(), "simulator failed:\n{}", sim.output());
    planner.wait_exit(Duration::from_secs(20))?;

    assert_eq!(field_u64(&rx_summary, "delivered")?, 8, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "gaps")?, 0, "{rx_summary}");
    assert_eq!(field_u64(&rx_summary, "rejected")?, 0, "{rx_summary}");
    assert_eq!(fields(&rx_summary)["in_order"], "true", "{rx_summary}");

    // Lock-step counts: the second decision of an episode has seen its first transition.
    let requests: Vec<String> = planner
        .output()
        .lines()
        .filter(|l| l.starts_with("request"))
        .map(String::from)
        .collect();
    assert_eq!(
        requests,
        vec![
            "request episode=0 stage=0 samples_sent=[0, 0, 0, 0]",
            "request episode=0 stage=1 samples_sent=[1, 0, 0, 0]",
            "request episode=1 stage=0 samples_sent=[1, 1, 1, 1]",
            "request episode=1 stage=1 samples_sent=[2, 1, 1, 1]",
        ],
        "planner saw:\n{}",
        planner.output()
    );
    Ok(())
}
