//! The stochastic DDP planner (ARCHITECTURE.md, “Stochastic DDP over the chain”): a batched screen of the whole action box
//! (a regular grid refined by a beam search), then multi-start projected gradient
//! ascent from its best plans with gradients from the backward pass, every start one
//! column of a single model batch.
//!
//! Actions are optimised in normalised coordinates `u = (a − lower)/(upper − lower)`
//! in `[0, 1]`, so that step sizes and tolerances do not depend on action units. Each
//! iteration evaluates one trial point per active start (one batched forward pass with
//! tape and one batched backward pass) and lets each start accept or reject its trial.

mod beam;
mod config;
mod fd;
mod local;
mod plan;
mod screen;
mod starts;
mod step;
mod unit;

pub use config::{DdpConfig, Refinement, StepRule};
pub(crate) use plan::finish_plan;
pub use plan::{Plan, PlanStats, StateDistribution};
pub(crate) use starts::initial_points;

use crate::chain::{Actions, Chain};
use crate::error::DdpError;
use crate::eval::Evaluator;
use nalgebra::DVector;
use rand::SeedableRng;
use rand::rngs::StdRng;
use std::time::Instant;
use unit::UnitBox;

/// Stochastic DDP: multi-start projected gradient ascent with batched evaluation.
#[derive(Debug, Clone, Default)]
pub struct DdpPlanner {
    config: DdpConfig,
}

impl DdpPlanner {
    /// A planner with these settings.
    pub fn new(config: DdpConfig) -> Self {
        Self { config }
    }

    /// The settings.
    pub fn config(&self) -> &DdpConfig {
        &self.config
    }

    /// Plans the actions of stages `stage..N` from the observed `x` (the state
    /// `x_stage`), starting from the caller's `warm_starts` (e.g. the best past
    /// episodes' actions, indexed by absolute stage) and the screen's `random_starts`
    /// best plans.
    pub fn plan(
        &self,
        chain: &Chain,
        stage: usize,
        x: &[f64],
        warm_starts: &[Actions],
    ) -> Result<Plan, DdpError> {
        let evaluator = Evaluator::new(chain, stage, x, self.config.eval)?;
        self.plan_with(&evaluator, warm_starts)
    }

    /// Re-plans at the stage reached, from its observed state, warm-started from the
    /// `previous` plan (its actions for the remaining stages) and any `extra` starts.
    pub fn replan(
        &self,
        chain: &Chain,
        stage: usize,
        x: &[f64],
        previous: &Plan,
        extra: &[Actions],
    ) -> Result<Plan, DdpError> {
        if previous.stage > stage {
            return Err(DdpError::Invalid {
                what: "previous plan",
                why: format!(
                    "it starts at stage {} after the stage reached {stage}",
                    previous.stage
                ),
            });
        }
        let mut warm = Vec::with_capacity(extra.len() + 1);
        warm.push(previous.actions.clone());
        warm.extend_from_slice(extra);
        self.plan(chain, stage, x, &warm)
    }

    /// Plans with a prepared evaluator (e.g. one with an uncertain observed state).
    pub fn plan_with(
        &self,
        evaluator: &Evaluator<'_>,
        warm_starts: &[Actions],
    ) -> Result<Plan, DdpError> {
        let started = Instant::now();
        let cfg = &self.config;
        config::validate(cfg)?;
        let mut rng = StdRng::seed_from_u64(cfg.seed);
        let mut stats = PlanStats::default();
        if evaluator.n_params() == 0 {
            stats.starts = 1;
            return finish_plan(evaluator, &DVector::zeros(0), stats, started);
        }
        let unit = UnitBox::new(evaluator);
        let u0 = screen::starting_points(evaluator, &unit, warm_starts, cfg, &mut rng, &mut stats)?;
        stats.starts = u0.len();
        let (best, u) = local::ascend(evaluator, &unit, u0, cfg, &mut stats, started)?;
        stats.best_start = best;
        let params = unit.to_params(&[&u]).column(0).into_owned();
        finish_plan(evaluator, &params, stats, started)
    }
}
