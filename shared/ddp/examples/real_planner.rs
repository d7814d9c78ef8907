//! Measures the planner on the real-model fixtures of `tests/data/real/`: for every
//! fixture state, the plan's `J` against the oracle's (`J ≥ J_ref − 0.01·|J_ref|` is a
//! hit) and the time per plan, summarised per fixture and stage.
//!
//! ```text
//! real_planner [--only SUBSTRING] [--seeds N] [--quiet] [KEY=VALUE ...]
//! ```
//!
//! `--only` keeps the fixtures whose name contains SUBSTRING; `--seeds N` plans with
//! planner seeds 0..N; KEY=VALUE sets a `DdpConfig` field (see `set` below).
//! `TASKLEVEL_DDP_FIXTURES=DIR` reads the fixtures of another directory.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../tests/common/mod.rs"]
mod common;

use common::real::*;
use common::relative_gap;
use std::collections::BTreeMap;
use std::time::Duration;
use tasklevel_ddp::{DdpConfig, DdpPlanner};

fn set(cfg: &mut DdpConfig, key: &str, value: &str) -> Result<(), Error> {
    match key {
        "random_starts" => cfg.random_starts = value.parse()?,
        "screening" => cfg.screening = value.parse()?,
        "max_iterations" => cfg.max_iterations = value.parse()?,
        "fd_starts" => cfg.fd_starts = value.parse()?,
        "fd_step" => cfg.fd_step = value.parse()?,
        "threads" => cfg.eval.threads = value.parse()?,
        "refine_levels" => cfg.refine.levels = value.parse()?,
        "refine_width" => cfg.refine.width = value.parse()?,
        "screening_distance" => cfg.screening_distance = value.parse()?,
        _ => return Err(format!("unknown key {key}").into()),
    }
    Ok(())
}

#[derive(Default)]
struct Tally {
    hits: usize,
    n: usize,
    times: Vec<Duration>,
    evaluations: usize,
    worst: f64,
}

fn main() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |f: &str| args.iter().any(|a| a == f);
    let value = |f: &str| {
        args.iter()
            .position(|a| a == f)
            .and_then(|i| args.get(i + 1))
    };
    let mut cfg = DdpConfig::default();
    for kv in args.iter().filter(|a| a.contains('=')) {
        let (k, v) = kv.split_once('=').ok_or("KEY=VALUE")?;
        set(&mut cfg, k, v)?;
    }
    let seeds: u64 = value("--seeds").map_or(Ok(1), |s| s.parse())?;
    let only = value("--only");
    let quiet = flag("--quiet");
    let mut tally: BTreeMap<(String, usize), Tally> = BTreeMap::new();
    for fx in load_all()? {
        if only.is_some_and(|o| !fx.file.name.contains(o.as_str())) {
            continue;
        }
        for s in &fx.file.states {
            fx.check_oracle(s)?;
            for seed in 0..seeds {
                let planner = DdpPlanner::new(DdpConfig {
                    seed,
                    ..cfg.clone()
                });
                let plan = planner.plan(fx.chain(s), s.stage, &s.x, &[])?;
                let gap = relative_gap(plan.value, s.j_ref);
                let hit = gap <= 0.01;
                let t = tally
                    .entry((
                        format!("{} ({})", fx.file.name, fx.file.source.net()),
                        s.stage,
                    ))
                    .or_default();
                t.n += 1;
                t.hits += usize::from(hit);
                t.times.push(plan.stats.wall_time);
                t.evaluations += plan.stats.evaluations;
                t.worst = t.worst.max(gap);
                if !quiet || !hit {
                    let ev = fx.evaluator(s)?;
                    let at: Vec<f64> = ev.pack(&plan.actions)?.iter().copied().collect();
                    if !hit {
                        println!("    plan {at:.4?}, oracle {:.4?}", s.plan_ref);
                    }
                    println!(
                        "{:<28} ep {:>2} stage {} seed {seed}: J_ref {:>10.6} J {:>10.6} gap {:>9.2e} {} {:>6.1} ms {:>6} evals",
                        fx.file.name,
                        s.episode,
                        s.stage,
                        s.j_ref,
                        plan.value,
                        gap,
                        if hit { "hit " } else { "MISS" },
                        plan.stats.wall_time.as_secs_f64() * 1e3,
                        plan.stats.evaluations
                    );
                }
            }
        }
    }
    println!(
        "\n{:<36} stage  hits/plans   hit rate  worst gap  median ms  max ms  evals/plan",
        "fixture (net)"
    );
    for ((fixture, stage), t) in &mut tally {
        t.times.sort();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        println!(
            "{fixture:<36} {stage:>5}  {:>4}/{:<5}  {:>8.1}%  {:>9.2e}  {:>9.1}  {:>6.1}  {:>10.0}",
            t.hits,
            t.n,
            100.0 * t.hits as f64 / t.n as f64,
            t.worst,
            ms(t.times[t.times.len() / 2]),
            ms(t.times[t.times.len() - 1]),
            t.evaluations as f64 / t.n as f64
        );
    }
    Ok(())
}
