//! Stochastic differential dynamic programming over a chain of learned sub-task models
//! (ARCHITECTURE.md, “Expected reward” and “Stochastic DDP over the chain”; Yamaguchi & Atkeson §4).
//!
//! A [`Chain`] describes a hierarchical task: states `x_0 … x_N`, one
//! [`StochasticModel`](tasklevel_models::StochasticModel) per stage mapping
//! `[x_n; a_n] → x_{n+1}` (state first, then the optional action), box bounds on the
//! actions and an optional [`Reward`] on every state. Given the stage reached and its
//! observed state, the planners maximise
//! `J = Σ_{k>n} E[R_k(x_k)] + κ·Σ_{k>n} std R_k(x_k)` over the remaining actions:
//!
//! - [`DdpPlanner`]: a batched screen of the action box (a grid refined by a beam
//!   search), then multi-start projected gradient ascent with gradients from a backward
//!   pass of vector-Jacobian products; every start is one column of one model batch;
//! - [`GridSearch`], [`RandomSearch`], [`Cem`]: derivative-free baselines over the same
//!   [`Evaluator`], each a [`Search`]; [`RefinedGrid`] (a dense grid refined around its best local maxima)
//!   is the oracle on real models.
//!
//! ```no_run
//! # use std::sync::Arc;
//! # use tasklevel_ddp::*;
//! # fn demo(m0: Arc<dyn tasklevel_models::StochasticModel>,
//! #         m1: Arc<dyn tasklevel_models::StochasticModel>) -> Result<(), DdpError> {
//! let chain = Chain::builder(vec![2, 3, 2])
//!     .model(0, m0)
//!     .model(1, m1)
//!     .action(0, Bounds::new(vec![0.0], vec![1.0])?)
//!     .reward(2, Arc::new(QuadraticReward::target(vec![0.5, 0.0], vec![100.0, 1.0])?))
//!     .build()?;
//! let planner = DdpPlanner::new(DdpConfig::default());
//! let plan = planner.plan(&chain, 0, &[0.1, -0.2], &[])?;
//! println!("a0 = {:?}, J = {}", plan.action(0), plan.value);
//! # Ok(()) }
//! ```

#![warn(missing_docs)]

mod carry;
mod chain;
mod error;
mod eval;
pub mod expectation;
mod linear;
mod planner;
mod refined;
mod reward;
mod search;

pub use carry::CarriedModel;
pub use chain::{Actions, Bounds, Chain, ChainBuilder};
pub use error::DdpError;
pub use eval::{BatchEvaluation, CovPropagation, EvalConfig, Evaluator, StateBatch};
pub use expectation::{ExpectationMethod, RewardMoments};
pub use linear::LinearGaussianModel;
pub use planner::{
    DdpConfig, DdpPlanner, Plan, PlanStats, Refinement, StateDistribution, StepRule,
};
pub use refined::{GridSurvey, RefinedGrid};
pub use reward::{FnReward, QuadraticReward, Reward};
pub use search::{Cem, GridSearch, RandomSearch, Search};
/// The hyper-parameters of [`StepRule::Adam`].
pub use tasklevel_models::Adam;
