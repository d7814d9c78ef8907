//! The planner on real learned models (`tests/data/real`: the stage models and observed
//! states of real learning runs) against the refined 41³ grid whose values the fixtures
//! store; a plan hits when `J ≥ J_ref − 0.01·|J_ref|`. The fixtures' models are rebuilt
//! from the runs' transitions once per test binary (a few seconds of training).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::real::*;
use common::relative_gap;
use std::sync::OnceLock;
use std::time::Duration;
use tasklevel_ddp::*;

/// Every fixture, loaded once for the tests of this binary.
fn fixtures() -> &'static [RealFixture] {
    static FIXTURES: OnceLock<Vec<RealFixture>> = OnceLock::new();
    FIXTURES.get_or_init(|| load_all().unwrap())
}

/// Plans every state of `fixtures` with `config`; returns (hits, plans) per stage.
fn hit_rates(fixtures: &[RealFixture], config: &DdpConfig) -> [(usize, usize); 2] {
    let planner = DdpPlanner::new(config.clone());
    let mut tally = [(0, 0); 2];
    let mut time = Duration::ZERO;
    for fx in fixtures {
        for s in &fx.file.states {
            fx.check_oracle(s).unwrap();
            let plan = planner.plan(fx.chain(s), s.stage, &s.x, &[]).unwrap();
            let gap = relative_gap(plan.value, s.j_ref);
            let t = &mut tally[s.stage.min(1)];
            t.1 += 1;
            t.0 += usize::from(gap <= 0.01);
            time += plan.stats.wall_time;
            println!(
                "{:<28} ep {:>2} stage {}: J_ref {:>10.6}, J {:>10.6}, gap {gap:>9.2e}, {:>5} evaluations",
                fx.file.name, s.episode, s.stage, s.j_ref, plan.value, plan.stats.evaluations
            );
        }
    }
    let n = tally[0].1 + tally[1].1;
    println!(
        "hits: stage 0 {}/{}, stage 1 {}/{}; mean {:.1} ms per plan",
        tally[0].0,
        tally[0].1,
        tally[1].0,
        tally[1].1,
        time.as_secs_f64() * 1e3 / n as f64
    );
    tally
}

#[test]
fn default_planner_is_within_one_percent_of_the_oracle_on_real_models() {
    let fixtures = fixtures();
    let states: usize = fixtures.iter().map(|f| f.file.states.len()).sum();
    assert!(fixtures.len() >= 3 && states >= 36, "{states} states");
    // The fixed task and the varied one (the episode's target in the reward).
    assert!(fixtures.iter().any(|f| f.chains.len() > 1));
    let [s0, s1] = hit_rates(fixtures, &DdpConfig::default());
    for (stage, (hits, n)) in [(0, s0), (1, s1)] {
        assert!(
            hits as f64 >= 0.95 * n as f64,
            "stage {stage}: {hits} of {n} plans within 1% of the oracle"
        );
    }
}

#[test]
fn plans_on_real_models_are_deterministic() {
    let fx = fixtures()
        .iter()
        .find(|f| f.file.name == "default-s1-e60")
        .expect("the default-s1-e60 fixture");
    let s = &fx.file.states[0];
    let cfg = DdpConfig {
        seed: 3,
        ..DdpConfig::default()
    };
    let a = DdpPlanner::new(cfg.clone())
        .plan(fx.chain(s), s.stage, &s.x, &[])
        .unwrap();
    let b = DdpPlanner::new(cfg.clone())
        .plan(fx.chain(s), s.stage, &s.x, &[])
        .unwrap();
    let threaded = DdpConfig {
        eval: EvalConfig {
            threads: 2,
            ..EvalConfig::default()
        },
        ..cfg
    };
    let c = DdpPlanner::new(threaded)
        .plan(fx.chain(s), s.stage, &s.x, &[])
        .unwrap();
    for p in [&b, &c] {
        assert_eq!(a.actions, p.actions);
        assert_eq!(a.value.to_bits(), p.value.to_bits());
        assert_eq!(a.stats.evaluations, p.stats.evaluations);
    }
}
