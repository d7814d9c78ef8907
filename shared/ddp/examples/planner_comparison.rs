//! Compares planners over the same learned models: stochastic DDP (the default config)
//! against a regular grid, uniform random search and CEM, on every state of the
//! real-model fixtures of `tests/data/real/` (chains a learning run produced, with an
//! oracle's J from a refined grid). Random search and CEM get as many plan evaluations as
//! DDP used on that state; the grid has 21 points per action dimension (9261 plans from
//! stage 0, 441 from stage 1). Per method and stage: plans within 1 % of the oracle's J,
//! the mean and worst relative gap, the median time per plan and the evaluations.
//!
//! ```text
//! cargo run --release -p tasklevel-ddp --example planner_comparison [-- --seeds N]
//! ```
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../tests/common/mod.rs"]
mod common;

use common::real::*;
use common::relative_gap;
use std::collections::BTreeMap;
use std::time::Duration;
use tasklevel_ddp::{
    Cem, DdpConfig, DdpPlanner, EvalConfig, GridSearch, Plan, RandomSearch, Search,
};

#[derive(Default)]
struct Tally {
    hits: usize,
    n: usize,
    gaps: Vec<f64>,
    times: Vec<Duration>,
    evaluations: usize,
}

impl Tally {
    fn add(&mut self, plan: &Plan, j_ref: f64) {
        let gap = relative_gap(plan.value, j_ref);
        self.n += 1;
        self.hits += usize::from(gap <= 0.01);
        self.gaps.push(gap);
        self.times.push(plan.stats.wall_time);
        self.evaluations += plan.stats.evaluations;
    }
}

const METHODS: [&str; 4] = ["ddp", "grid 21", "random", "cem"];

fn main() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seeds: u64 = args
        .iter()
        .position(|a| a == "--seeds")
        .and_then(|i| args.get(i + 1))
        .map_or(Ok(1), |s| s.parse())?;
    let eval = EvalConfig::default();
    let mut tally: BTreeMap<(usize, usize), Tally> = BTreeMap::new();
    for fx in load_all()? {
        for s in &fx.file.states {
            fx.check_oracle(s)?;
            let chain = fx.chain(s);
            for seed in 0..seeds {
                let ddp = DdpPlanner::new(DdpConfig {
                    seed,
                    ..DdpConfig::default()
                })
                .plan(chain, s.stage, &s.x, &[])?;
                let budget = ddp.stats.evaluations.max(1);
                let grid = GridSearch::new(21).plan(chain, s.stage, &s.x, eval, &[])?;
                let random = RandomSearch {
                    samples: budget,
                    seed,
                    ..RandomSearch::default()
                }
                .plan(chain, s.stage, &s.x, eval, &[])?;
                let cem_default = Cem::default();
                let cem = Cem {
                    iterations: budget.div_ceil(cem_default.population).max(1),
                    seed,
                    ..cem_default
                }
                .plan(chain, s.stage, &s.x, eval, &[])?;
                for (m, plan) in [&ddp, &grid, &random, &cem].into_iter().enumerate() {
                    tally.entry((s.stage, m)).or_default().add(plan, s.j_ref);
                }
            }
        }
    }
    println!("stage  method    within 1 %   mean gap  worst gap  median ms  evals/plan");
    for ((stage, m), t) in &mut tally {
        t.times.sort();
        let ms = t.times[t.times.len() / 2].as_secs_f64() * 1e3;
        let mean_gap = t.gaps.iter().sum::<f64>() / t.gaps.len() as f64;
        let worst = t.gaps.iter().copied().fold(0.0, f64::max);
        println!(
            "{stage:>5}  {:<8} {:>5}/{:<5} {:>10.2e} {:>10.2e} {:>10.1} {:>11.0}",
            METHODS[*m],
            t.hits,
            t.n,
            mean_gap,
            worst,
            ms,
            t.evaluations as f64 / t.n as f64
        );
    }
    Ok(())
}
