//! Physics and episode tests with ~100 spheres (run in release:
//! `cargo test --release -p tasklevel-simulator`).

#![allow(clippy::unwrap_used)]

use tasklevel_simulator::scene::Scene;
use tasklevel_simulator::{
    CollectSink, EpisodeSummary, FixedActions, RandomActions, SimConfig, StopReason, run_episode,
};
use tasklevel_task::{FeatureSet, NUM_STATES, Strategy};

fn cfg100() -> SimConfig {
    SimConfig {
        particles: 100,
        ..SimConfig::default()
    }
}

fn episode(cfg: &SimConfig, seed: u64, a0: f64, x: f64, z: f64) -> (EpisodeSummary, CollectSink) {
    let mut src = FixedActions {
        grasp: a0,
        pour: [x, z],
        strategy: tasklevel_task::Strategy::Tip,
        shake: [0.006, 5.0],
    };
    let mut sink = CollectSink::default();
    let s = run_episode(cfg, seed, &mut src, &mut sink).unwrap();
    (s, sink)
}

fn check_accounting(s: &EpisodeSummary, n: usize) {
    assert_eq!(s.counts.len(), NUM_STATES);
    for (k, c) in s.counts.iter().enumerate() {
        assert_eq!(c.lost, 0, "boundary {k}: lost spheres {c:?}");
        assert_eq!(c.in_walls, 0, "boundary {k}: spheres inside walls {c:?}");
        assert_eq!(
            c.source + c.flight + c.receiver + c.spilled,
            n,
            "boundary {k}: {c:?}"
        );
    }
    assert!(s.record.particles_conserved);
}

#[test]
fn conservation_and_no_tunnelling_for_several_actions() {
    let cfg = cfg100();
    // Centre pour, spill beside, a low pour that hits the rim, a low grasp near the wall.
    for (seed, a) in [
        (3, [0.5, 0.0, 0.11]),
        (4, [0.2, 0.15, 0.05]),
        (5, [0.5, 0.0, 0.0]),
        (6, [0.0, -0.06, 0.02]),
    ] {
        let (s, sink) = episode(&cfg, seed, a[0], a[1], a[2]);
        check_accounting(&s, cfg.particles);
        assert_eq!(sink.transitions.len(), 4);
        assert_eq!(sink.summaries.len(), 1);
        // Transitions chain: y of stage n is x of stage n+1.
        for n in 0..3 {
            assert_eq!(sink.transitions[n].y, sink.transitions[n + 1].x);
        }
        for (n, t) in sink.transitions.iter().enumerate() {
            assert_eq!(t.stage, n);
            assert_eq!(t.x, s.states[n]);
            assert_eq!(t.y, s.states[n + 1]);
        }
        // Initially everything is in the source.
        assert_eq!(s.counts[0].source, cfg.particles);
        assert!((0.0..=1.0).contains(&s.record.poured) && (0.0..=1.0).contains(&s.record.spilled));
    }
}

/// The lowest pouring points beside the receiver: the source cup is taller than the
/// receiver, so an upright cup with its lip at rim height reaches into the table, and
/// righting it about a low lip swings its bottom down. Spheres pressed between the
/// kinematic cup and the table used to go through it.
#[test]
fn low_pours_beside_the_receiver_keep_the_cup_above_the_table() {
    let cfg = cfg100();
    for (seed, a) in [
        (5, [1.0, -0.1, 0.0]),
        (6, [1.0, 0.15, 0.0]),
        (8, [0.0, -0.15, 0.0]),
        (8, [0.0, -0.1, 0.0]),
    ] {
        let (s, _) = episode(&cfg, seed, a[0], a[1], a[2]);
        check_accounting(&s, cfg.particles);
    }
}

#[test]
fn deterministic_bit_for_bit() {
    let cfg = cfg100();
    let run = || {
        let mut src = RandomActions::new(11, cfg.bounds.clone());
        let mut sink = CollectSink::default();
        let s = run_episode(&cfg, 42, &mut src, &mut sink).unwrap();
        (s, sink)
    };
    let (a, sa) = run();
    let (b, sb) = run();
    assert!(a.deterministic_eq(&b), "{a:?}\n{b:?}");
    // Shaking (random amplitude and frequency) too.
    let cfg_shake = shaking(&cfg);
    let shake = || {
        let mut src = RandomActions::with_strategies(12, cfg.bounds.clone(), &[Strategy::Shake]);
        run_episode(&cfg_shake, 43, &mut src, &mut CollectSink::default()).unwrap()
    };
    let (c, d) = (shake(), shake());
    // Actions by sub-process id: a0, a1, none for tipping's and the amounts', shaking's.
    assert_eq!(c.record.actions.len(), 5);
    assert_eq!(c.record.actions[4].len(), 2);
    assert!(c.deterministic_eq(&d), "{c:?}\n{d:?}");
    let bits = |s: &EpisodeSummary| -> Vec<u64> {
        s.states.iter().flatten().map(|v| v.to_bits()).collect()
    };
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(a.record.ret.to_bits(), b.record.ret.to_bits());
    assert_eq!(sa.transitions, sb.transitions);
}

#[test]
fn pour_over_centre_fills_and_beside_spills() {
    let cfg = cfg100();
    let (good, _) = episode(&cfg, 7, 0.5, 0.0, 0.11);
    let left = good.raw[3].flow.left_source;
    assert!(left > 0.3, "little material left the source: {good:?}");
    assert!(
        good.record.poured > 0.8 * left,
        "centre pour: poured {} of {} left",
        good.record.poured,
        left
    );
    // 15 cm beside: the spill limit stops the pour early; what left is spilled.
    let (bad, _) = episode(&cfg, 7, 0.5, 0.15, 0.11);
    let left = bad.raw[3].flow.left_source;
    assert!(left > 0.0);
    assert!(
        bad.record.spilled > 0.8 * left && bad.record.poured < 0.02,
        "15 cm beside: poured {} spilled {} of {} left",
        bad.record.poured,
        bad.record.spilled,
        left
    );
    assert!(good.record.ret > bad.record.ret);
}

#[test]
fn higher_target_pours_more() {
    let mut last = -1.0;
    for target in [0.2, 0.45, 0.7] {
        let cfg = SimConfig { target, ..cfg100() };
        let (s, _) = episode(&cfg, 8, 0.5, 0.0, 0.11);
        assert!(
            s.record.poured > last,
            "target {target}: poured {} after {last}",
            s.record.poured
        );
        last = s.record.poured;
    }
}

#[test]
fn grasp_height_changes_the_outcome() {
    let cfg = cfg100();
    let (low, _) = episode(&cfg, 9, 0.0, 0.0, 0.11);
    let (high, _) = episode(&cfg, 9, 1.0, 0.0, 0.11);
    // Same receiver (same seed), so x0 agrees and x1's grasp component differs.
    assert_eq!(low.states[0], high.states[0]);
    let names = cfg.feature_set.feature_names(1).unwrap();
    let g = names.iter().position(|n| n == "grasp_h").unwrap();
    assert!(high.states[1][g] - low.states[1][g] > 0.5);
    // The flow centre (x3[0]) moves: the front finger of a high grasp stands above the
    // rim, in the stream, and pushes it outward.
    let dx = (low.states[3][0] - high.states[3][0]).abs();
    assert!(
        dx > 0.01,
        "flow centre low {:?} high {:?}",
        low.states[3],
        high.states[3]
    );
}

#[test]
fn low_pour_collides_with_receiver() {
    let cfg = cfg100();
    let (s, _) = episode(&cfg, 10, 0.5, 0.0, 0.0);
    assert!(
        s.raw[2].collision > 0.0,
        "no collision observed: {:?}",
        s.raw[2]
    );
    assert!(s.guard_stopped);
    // The guarded stop leaves the lip above the commanded height.
    assert!(s.raw[2].lip[2] > 0.02);
    // A high pour does not collide.
    let (s, _) = episode(&cfg, 10, 0.5, 0.0, 0.14);
    assert_eq!(s.raw[2].collision, 0.0);
}

#[test]
fn feature_dims_every_set_and_random_receiver() {
    for set in FeatureSet::ALL {
        let cfg = SimConfig {
            feature_set: set,
            ..cfg100()
        };
        let mut src = RandomActions::new(1, cfg.bounds.clone());
        let mut sink = CollectSink::default();
        let s = run_episode(&cfg, 12, &mut src, &mut sink).unwrap();
        for (n, x) in s.states.iter().enumerate() {
            assert_eq!(x.len(), set.dims()[n], "{set} x{n}");
            assert!(x.iter().all(|v| v.is_finite()), "{set} x{n} = {x:?}");
        }
        for (t, sub) in sink.transitions.iter().zip([1usize, 2, 0, 0]) {
            assert_eq!(t.a.len(), sub);
        }
        for (a, b) in s
            .record
            .actions
            .iter()
            .zip([cfg.bounds.grasp, cfg.bounds.pour_x])
        {
            assert!(a[0] >= b[0] && a[0] <= b[1]);
        }
    }
    // The receiver position is random per episode, inside the configured range.
    let cfg = cfg100();
    let mut xs = Vec::new();
    for seed in [20, 21] {
        let (s, _) = episode(&cfg, seed, 0.5, 0.0, 0.11);
        let x0 = &s.states[0];
        let (x_lo, x_hi) = cfg.variation.receiver_x.span();
        let (y_lo, y_hi) = cfg.variation.receiver_y.span();
        assert!(x0[0] >= x_lo - 0.005 && x0[0] <= x_hi + 0.005);
        assert!(x0[1] >= y_lo - 0.005 && x0[1] <= y_hi + 0.005);
        xs.push(x0.clone());
    }
    assert_ne!(xs[0], xs[1]);
}

#[test]
fn thousand_spheres_fit_and_stay_put() {
    let cfg = SimConfig {
        particles: 1000,
        ..SimConfig::default()
    };
    let setup = tasklevel_simulator::variation::EpisodeSetup {
        receiver: [0.26, 0.0],
        ..cfg.setup(1)
    };
    let mut scene = Scene::new(&cfg, &setup, 1).unwrap();
    for _ in 0..60 {
        scene.step();
    }
    let c = scene.boundary_counts();
    assert_eq!(c.source, 1000, "{c:?}");
    assert_eq!(c.in_walls, 0);
}

/// A bus client will be one object that both answers actions and receives transitions.
#[derive(Default)]
struct OneObject {
    requests: Vec<(usize, usize)>,
    transitions: usize,
    summaries: usize,
}

impl tasklevel_simulator::ActionSource for OneObject {
    fn actions(
        &mut self,
        _episode: u64,
        stage: usize,
        state: &[f64],
    ) -> Result<Vec<f64>, tasklevel_simulator::BoxError> {
        self.requests.push((stage, state.len()));
        // Out of bounds on purpose: the episode clamps.
        Ok(if stage == 0 {
            vec![2.0]
        } else {
            vec![0.0, 0.11]
        })
    }
}

impl tasklevel_simulator::TransitionSink for OneObject {
    fn transition(
        &mut self,
        _t: &tasklevel_simulator::Transition,
    ) -> Result<(), tasklevel_simulator::BoxError> {
        self.transitions += 1;
        Ok(())
    }
    fn episode_end(&mut self, _s: &EpisodeSummary) -> Result<(), tasklevel_simulator::BoxError> {
        self.summaries += 1;
        Ok(())
    }
}

#[test]
fn single_io_object_and_clamped_actions() {
    let cfg = cfg100();
    let mut io = OneObject::default();
    let opts = tasklevel_simulator::EpisodeOptions::default();
    let s = tasklevel_simulator::run_episode_io(&cfg, 30, &opts, &mut io).unwrap();
    let dims = cfg.feature_set.dims();
    assert_eq!(io.requests, vec![(0, dims[0]), (1, dims[1])]);
    assert_eq!((io.transitions, io.summaries), (4, 1));
    assert_eq!(s.record.actions[0], vec![1.0]);
}

fn shaking(cfg: &SimConfig) -> SimConfig {
    SimConfig {
        strategies: vec![Strategy::Shake],
        ..cfg.clone()
    }
}

fn shake_episode(
    cfg: &SimConfig,
    seed: u64,
    a: [f64; 3],
    shake: [f64; 2],
) -> (EpisodeSummary, CollectSink) {
    let mut src = FixedActions {
        grasp: a[0],
        pour: [a[1], a[2]],
        strategy: Strategy::Shake,
        shake,
    };
    let mut sink = CollectSink::default();
    let s = run_episode(&shaking(cfg), seed, &mut src, &mut sink).unwrap();
    (s, sink)
}

/// Shaking over the centre, beside the receiver and low by the table, gentle and at the
/// bounds' most violent: every sphere accounted for, the cup kept out of the table, and
/// the shake's actions in the flow-control transition.
#[test]
fn shaking_conserves_particles_and_keeps_the_cup_above_the_table() {
    let cfg = cfg100();
    let [a_hi, f_hi] = [cfg.bounds.shake_amplitude[1], cfg.bounds.shake_frequency[1]];
    for (seed, a, shake) in [
        (3, [0.5, 0.0, 0.08], [0.003, 5.0]),
        (4, [0.5, 0.0, 0.08], [a_hi, f_hi]),
        (5, [1.0, -0.1, 0.0], [a_hi, f_hi]),
        (6, [0.0, 0.15, 0.0], [0.006, 2.0]),
    ] {
        let (s, sink) = shake_episode(&cfg, seed, a, shake);
        check_accounting(&s, cfg.particles);
        assert_eq!(s.strategy, Strategy::Shake);
        assert_eq!(sink.transitions.len(), 4);
        assert_eq!(sink.transitions[2].a, shake.to_vec(), "seed {seed}");
        // Shaking's transition is its own sub-process's (id 4), from x2 to x3.
        assert_eq!(sink.transitions[2].stage, 4);
        // Actions by sub-process id: shaking's is 4.
        assert_eq!(s.record.actions.len(), 5);
        assert_eq!(s.record.actions[4], shake.to_vec());
        assert!(s.record.actions[2].is_empty() && s.record.actions[3].is_empty());
        for n in 0..3 {
            assert_eq!(sink.transitions[n].y, sink.transitions[n + 1].x);
        }
    }
}

/// The shake's amplitude and frequency set how fast the material comes out at the
/// shaking tilt: with a target the flow cannot reach in the timeout, a gentle shake gets
/// less out than a strong one; a moderate shake stops at a reachable target.
#[test]
fn the_shake_sets_the_outflow_and_stops_at_the_target() {
    let cfg = SimConfig {
        target: 0.9,
        ..cfg100()
    };
    let a = [0.5, 0.0, 0.08];
    let (gentle, _) = shake_episode(&cfg, 3, a, [0.002, 2.0]);
    let (strong, _) = shake_episode(&cfg, 3, a, [0.008, 4.0]);
    let left = |s: &EpisodeSummary| s.raw[3].flow.left_source;
    assert!(
        left(&gentle) + 0.1 < left(&strong),
        "gentle {} strong {}",
        left(&gentle),
        left(&strong)
    );
    assert_ne!(gentle.stop_reason, StopReason::Target);
    let cfg = SimConfig {
        target: 0.4,
        ..cfg100()
    };
    for seed in [3, 4] {
        let (s, _) = shake_episode(&cfg, seed, a, [0.003, 5.0]);
        assert_eq!(s.stop_reason, StopReason::Target, "seed {seed}");
        assert!(
            (s.record.poured - 0.4).abs() < 0.06,
            "seed {seed}: {}",
            s.record.poured
        );
    }
}
