//! The pouring controller and the stage states, with the default scene (250 spheres):
//! the lip stays at the pouring point while the cup tips, the target stop lands on the
//! target, an off-target pour stops on the spill limit early, and each stage state
//! carries what the next stage's outcome depends on. Run in release:
//! `cargo test --release -p tasklevel-simulator --test pouring`.

#![allow(clippy::unwrap_used)]

use tasklevel_simulator::{
    CollectSink, EpisodeSummary, FixedActions, SimConfig, StopReason, run_episode,
};

fn episode(cfg: &SimConfig, seed: u64, a0: f64, x: f64, z: f64) -> EpisodeSummary {
    let mut src = FixedActions {
        grasp: a0,
        pour: [x, z],
        strategy: tasklevel_task::Strategy::Tip,
        shake: [0.006, 5.0],
    };
    run_episode(cfg, seed, &mut src, &mut CollectSink::default()).unwrap()
}

/// A pouring point whose stream lands well inside the receiver (the stream lands
/// about 2 cm beyond the lip).
const CENTRED: [f64; 2] = [-0.02, 0.08];

#[test]
fn the_lip_stays_at_the_pouring_point_while_tipping() {
    let cfg = SimConfig::default();
    for (seed, a0, x, z) in [
        (1, 0.0, -0.02, 0.08),
        (2, 0.5, 0.04, 0.12),
        (3, 1.0, -0.06, 0.04),
    ] {
        let s = episode(&cfg, seed, a0, x, z);
        assert!(!s.guard_stopped, "a0 {a0} ({x}, {z}) collided on the way");
        assert!(
            s.lip_deviation <= 0.005,
            "a0 {a0} ({x}, {z}): the lip moved {:.4} m from the pouring point",
            s.lip_deviation
        );
        // x2 reports the lip where it was planned.
        let lip = s.raw[2].lip;
        assert!(
            (lip[0] - x).abs() < 0.003 && (lip[2] - z).abs() < 0.003,
            "{lip:?}"
        );
    }
}

#[test]
fn the_target_stop_lands_on_the_target() {
    let cfg = SimConfig::default();
    for seed in 1..=5 {
        let s = episode(&cfg, seed, 0.5, CENTRED[0], CENTRED[1]);
        assert_eq!(s.stop_reason, StopReason::Target, "seed {seed}");
        assert!(
            (s.record.poured - cfg.target).abs() <= 0.03,
            "seed {seed}: poured {:.3} for target {}",
            s.record.poured,
            cfg.target
        );
        assert!(
            s.record.spilled <= 0.01,
            "seed {seed}: spilled {:.3}",
            s.record.spilled
        );
    }
    for target in [0.3, 0.7] {
        let cfg = SimConfig {
            target,
            ..SimConfig::default()
        };
        let s = episode(&cfg, 6, 0.5, CENTRED[0], CENTRED[1]);
        assert!(
            (s.record.poured - target).abs() <= 0.03,
            "target {target}: poured {:.3}",
            s.record.poured
        );
    }
}

#[test]
fn an_off_target_pour_stops_on_the_spill_limit_early() {
    let cfg = SimConfig::default();
    for (seed, x) in [(1, 0.05), (2, -0.1)] {
        let s = episode(&cfg, seed, 0.5, x, 0.08);
        assert_eq!(s.stop_reason, StopReason::SpillLimit, "seed {seed} x {x}");
        assert!(
            s.spill_at_stop <= 0.10,
            "seed {seed} x {x}: {:.3} spilled before the stop",
            s.spill_at_stop
        );
        // What was already falling and what comes out while rotating back lands too.
        assert!(
            s.record.spilled <= 0.15 && s.record.poured < 0.05,
            "seed {seed} x {x}: poured {:.3} spilled {:.3}",
            s.record.poured,
            s.record.spilled
        );
    }
}

/// Largest difference of the flow centre's x (x3[0]) over the episodes.
fn centre_range(v: &[EpisodeSummary]) -> f64 {
    let c: Vec<f64> = v.iter().map(|s| s.states[3][0]).collect();
    c.iter().copied().fold(f64::MIN, f64::max) - c.iter().copied().fold(f64::MAX, f64::min)
}

#[test]
fn x2_carries_what_the_flow_depends_on() {
    let cfg = SimConfig::default();
    let (x, z) = (CENTRED[0], CENTRED[1]);
    // Noise: the same actions, other receivers (seeds).
    let same: Vec<EpisodeSummary> = (1..=3).map(|seed| episode(&cfg, seed, 0.3, x, z)).collect();
    let noise = centre_range(&same);
    // Mid-height grasps (the front finger below the rim, the fingers clear of the
    // cup's bottom): x2 differs in the grasp component only, and the flow does not
    // depend on it beyond the noise.
    let low: Vec<EpisodeSummary> = [0.2, 0.45, 0.7]
        .iter()
        .map(|&a0| episode(&cfg, 1, a0, x, z))
        .collect();
    for s in &low {
        let lip = s.raw[2].lip;
        assert!((lip[0] - x).abs() < 0.003 && (lip[2] - z).abs() < 0.003);
    }
    let spread = centre_range(&low);
    assert!(
        spread <= noise.max(0.002) + 0.002,
        "flow centre moves {spread:.4} m with a0 at fixed lip (seed noise {noise:.4})"
    );
    // A grasp high enough that the finger stands in the stream moves the flow: that is
    // why x2 carries the grasp height.
    let high = episode(&cfg, 1, 1.0, x, z);
    let shift = high.states[3][0] - low[1].states[3][0];
    assert!(
        shift > 0.008,
        "a0 = 1 moved the flow centre by {shift:.4} m only"
    );
    assert!(high.raw[2].grasp_height - low[1].raw[2].grasp_height > 0.3);
}

#[test]
fn x4_follows_from_x3_whatever_the_actions() {
    let cfg = SimConfig::default();
    // Different grasps and pouring points, several of which give the same flow.
    let runs: Vec<EpisodeSummary> = [
        (0.0, -0.04, 0.08),
        (0.5, -0.04, 0.08),
        (0.5, -0.04, 0.14),
        (1.0, -0.06, 0.08),
        (0.5, -0.02, 0.04),
        (0.7, -0.02, 0.12),
        (0.3, -0.025, 0.14),
        (0.5, 0.06, 0.08),
        (0.2, 0.06, 0.12),
    ]
    .iter()
    .map(|&(a0, x, z)| episode(&cfg, 2, a0, x, z))
    .collect();
    let mut pairs = 0;
    for (i, a) in runs.iter().enumerate() {
        for b in &runs[i + 1..] {
            let (x3a, x3b) = (&a.states[3], &b.states[3]);
            // x3: where the stream crossed the rim plane (centre x, y, spread), then
            // the context (the same here: one seed).
            let close = (x3a[0] - x3b[0]).abs() < 0.006
                && (x3a[1] - x3b[1]).abs() < 0.006
                && (x3a[2] - x3b[2]).abs() < 0.004;
            if !close {
                continue;
            }
            pairs += 1;
            // The flow controller stops at the target whatever the actions: x4 may
            // differ by the noise of its stop only (a few grains of 250: ±0.02 here).
            let tol = 0.03;
            assert!(
                (a.record.poured - b.record.poured).abs() <= tol
                    && (a.record.spilled - b.record.spilled).abs() <= tol,
                "same x3 {x3a:?} ~ {x3b:?}, actions {:?} vs {:?}: x4 {:?} vs {:?}",
                a.record.actions,
                b.record.actions,
                a.states[4],
                b.states[4]
            );
        }
    }
    assert!(
        pairs >= 4,
        "only {pairs} pairs of episodes with the same x3"
    );
}
