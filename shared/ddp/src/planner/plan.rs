//! What a planner returns: the plan, its predicted state distributions and statistics.

use crate::chain::Actions;
use crate::error::DdpError;
use crate::eval::{BatchEvaluation, Evaluator};
use nalgebra::{DMatrix, DVector};
use std::time::{Duration, Instant};

/// The predicted distribution of one state under a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct StateDistribution {
    /// `E[x_k]`.
    pub mean: DVector<f64>,
    /// `Cov[x_k]` as predicted (full).
    pub cov: DMatrix<f64>,
    /// `E[R_k]` (0 without reward and at the observed state).
    pub reward_mean: f64,
    /// `std R_k`.
    pub reward_std: f64,
}

/// What a planner did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlanStats {
    /// Number of starting points (warm + random) or candidates of a search.
    pub starts: usize,
    /// Optimisation iterations after the initial evaluation (each: one batch with
    /// backward pass for the gradient-phase trials, one forward-only batch for
    /// finite-difference points).
    pub iterations: usize,
    /// Plans evaluated (columns through the chain, all passes counted).
    pub evaluations: usize,
    /// Batched passes through the chain.
    pub batches: usize,
    /// Starts that stopped on a tolerance before the iteration cap.
    pub converged: usize,
    /// Index of the start the plan came from (warm starts first).
    pub best_start: usize,
    /// Wall time.
    pub wall_time: Duration,
}

/// A plan for stages `stage..N` with its predicted outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The stage planned from.
    pub stage: usize,
    /// Actions by absolute stage (`None` before `stage` and at stages without action).
    pub actions: Actions,
    /// Predicted states `x_stage … x_N` (`states[k − stage]`; the first is the observed
    /// state).
    pub states: Vec<StateDistribution>,
    /// `J = expected_return + κ·spread`.
    pub value: f64,
    /// `Σ_{k>stage} E[R_k]`.
    pub expected_return: f64,
    /// `Σ_{k>stage} std R_k`.
    pub spread: f64,
    /// Statistics.
    pub stats: PlanStats,
}

impl Plan {
    /// The planned action of stage `n`.
    pub fn action(&self, n: usize) -> Option<&DVector<f64>> {
        self.actions.get(n).and_then(Option::as_ref)
    }

    /// The predicted distribution of state `x_k` (`k ≥ stage`).
    pub fn state(&self, k: usize) -> Option<&StateDistribution> {
        k.checked_sub(self.stage).and_then(|i| self.states.get(i))
    }
}

/// Builds a [`Plan`] from one column of an evaluation.
fn plan_from_column(
    evaluator: &Evaluator<'_>,
    params: &DMatrix<f64>,
    eval: &BatchEvaluation,
    col: usize,
    stats: PlanStats,
) -> Result<Plan, DdpError> {
    let value = eval.value.get(col).copied().unwrap_or(f64::NEG_INFINITY);
    if !value.is_finite() {
        return Err(DdpError::Numerical(
            "no plan with a finite predicted value".into(),
        ));
    }
    let p: Vec<f64> = params.column(col).iter().copied().collect();
    let states = eval
        .states
        .iter()
        .map(|s| StateDistribution {
            mean: s.mean.column(col).into_owned(),
            cov: s.cov[col].clone(),
            reward_mean: s.reward_mean[col],
            reward_std: s.reward_std[col],
        })
        .collect();
    Ok(Plan {
        stage: evaluator.stage(),
        actions: evaluator.unpack(&p),
        states,
        value,
        expected_return: eval.expected_return[col],
        spread: eval.spread[col],
        stats,
    })
}

/// Evaluates one parameter vector and builds its plan.
pub(crate) fn finish_plan(
    evaluator: &Evaluator<'_>,
    params: &DVector<f64>,
    mut stats: PlanStats,
    started: Instant,
) -> Result<Plan, DdpError> {
    let m = DMatrix::from_column_slice(params.len(), 1, params.as_slice());
    let eval = evaluator.evaluate(&m)?;
    stats.evaluations += 1;
    stats.batches += 1;
    stats.wall_time = started.elapsed();
    plan_from_column(evaluator, &m, &eval, 0, stats)
}
