//! What the planner knows (the latest model of every sub-process, past episodes) and how
//! it answers a plan request: exploratory random actions until every remaining stage of
//! a branch is predictable, stochastic DDP over the chain of learned models after that.
//! The task branches after the move, one branch per flow-control strategy: each branch
//! the request allows is planned and the best answered.

use crate::config::{Exploration, PlanMethod, PlannerConfig, Uncertainty};
use crate::memory::{Outcome, PastEpisode};
use anyhow::{Context, Result, bail};
use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::sync::Arc;
use tasklevel_ddp::{
    Actions, Bounds, CarriedModel, Cem, Chain, CovPropagation, DdpConfig, DdpPlanner, EvalConfig,
    Evaluator, GridSearch, Plan, QuadraticReward, RandomSearch, Refinement, Search,
};
use tasklevel_models::{AnyModel, StochasticModel};
use tasklevel_msgs::{
    ActionVec, EpisodeSummary, MAX_STAGES, ModelUpdate, PLAN_FLAG_EXPLORE, PLAN_FLAG_LOCK_STEP,
    PLAN_RESP_EXPLORATORY, PLAN_RESP_INVALID_REQUEST, PLAN_RESP_REPLAYED, PLAN_RESP_TIMED_OUT,
    PlanRequest, PlanResponse, PlannerStats,
};
use tasklevel_process::ProcessConfig;
use tasklevel_task::{ChainSpec, NUM_SUBPROCESSES, Reward, RewardWeights, Strategy, SubProcess};

/// How many of the nearest past contexts the nearest-context baseline chooses from.
pub const NEAREST_CONTEXTS: usize = 3;

/// One branch of the task: a flow-control strategy and the ids of its sub-processes by
/// position in the chain (position `p` takes `x_p` to `x_{p+1}`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Branch {
    /// The strategy.
    pub strategy: Strategy,
    /// Sub-process id per position.
    pub ids: [usize; NUM_SUBPROCESSES],
}

/// A stage's current model.
#[derive(Clone)]
pub struct StageModel {
    /// Samples of this run it was trained on.
    pub version: u64,
    /// Samples it holds: `version` and those of an earlier run it learned first.
    pub samples: u64,
    /// The decoded model, its dimensions checked against the stage's.
    pub model: Arc<dyn StochasticModel>,
}

impl std::fmt::Debug for StageModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StageModel")
            .field("version", &self.version)
            .field("samples", &self.samples)
            .finish()
    }
}

/// The planner's state, free of IPC.
#[derive(Debug)]
pub struct PlannerCore {
    /// The task's chain (dimensions, bounds) for the configured feature set.
    pub spec: ChainSpec,
    /// The validated configuration.
    pub config: PlannerConfig,
    models: Vec<Option<StageModel>>,
    /// (Source, episode) → what the planner keeps of it: free-running senders number
    /// their episodes each from 0.
    past: BTreeMap<(u32, u64), Past>,
}

/// A past episode as the planner uses it.
#[derive(Debug, Clone)]
struct Past {
    /// The return it was given (under its own reward).
    ret: f64,
    /// To score it under other reward weights.
    outcome: Outcome,
    /// Its actions by sub-process id.
    actions: Actions,
    /// The flow-control strategy it ran.
    strategy: Strategy,
    /// Its first state x0: the context it ran in.
    x0: Vec<f64>,
    /// The models' predicted return for it on its branch (planned episodes only).
    predicted: Option<f64>,
}

impl Past {
    /// Its actions by position on `b`, when it ran `b`'s strategy and has an action for
    /// every position from `n` on that takes one.
    fn on_branch(&self, b: &Branch, n: usize, spec: &ChainSpec) -> Option<Actions> {
        if self.strategy != b.strategy {
            return None;
        }
        let by_position: Actions = b
            .ids
            .iter()
            .map(|&id| self.actions.get(id).cloned().flatten())
            .collect();
        (n..NUM_SUBPROCESSES)
            .all(|p| spec.stages[b.ids[p]].action_dim == 0 || by_position[p].is_some())
            .then_some(by_position)
    }

    /// How well it did its own task, with misses weighed as the request weighs them
    /// (a run that raises its spill weight ranks its past episodes by what it asks now).
    fn score(&self, weights: RewardWeights) -> f64 {
        self.outcome.score(self.ret, weights)
    }
}

/// The pouring task's end reward as the planner's quadratic in `x4 = (poured / target,
/// spill)`: `R = −w_t target² (1 − x4[0])² − w_s x4[1]²`.
pub fn end_reward(reward: &Reward) -> Result<QuadraticReward> {
    QuadraticReward::target(vec![1.0, 0.0], reward.x4_weights().to_vec())
        .map_err(|e| anyhow::anyhow!("end reward: {e}"))
}

/// Per component of x0, the spread (max − min) over `states`; what context distances
/// are measured in (0 for a component that never varied: there only equality matches).
fn context_scales<'a>(states: impl Iterator<Item = &'a [f64]>, dim: usize) -> Vec<f64> {
    let mut lo = vec![f64::INFINITY; dim];
    let mut hi = vec![f64::NEG_INFINITY; dim];
    for x in states.filter(|x| x.len() == dim) {
        for (i, &v) in x.iter().enumerate() {
            lo[i] = lo[i].min(v);
            hi[i] = hi[i].max(v);
        }
    }
    lo.iter()
        .zip(&hi)
        .map(|(l, h)| if h > l { h - l } else { 0.0 })
        .collect()
}

/// The components' differences of `a` and `b` in units of `scales` (infinite where a
/// component that never varied differs, or the lengths differ).
fn scaled_differences<'a>(
    a: &'a [f64],
    b: &'a [f64],
    scales: &'a [f64],
) -> impl Iterator<Item = f64> + 'a {
    let mismatch = (a.len() != b.len() || a.len() != scales.len()).then_some(f64::INFINITY);
    mismatch.into_iter().chain(
        a.iter()
            .zip(b)
            .zip(scales)
            .map(|((x, y), s)| match (x - y).abs() {
                0.0 => 0.0,
                d if *s > 0.0 => d / s,
                _ => f64::INFINITY,
            }),
    )
}

impl PlannerCore {
    /// A planner without models or past episodes; errors when `config` does not
    /// validate.
    pub fn new(config: PlannerConfig) -> Result<Self> {
        config.validate()?;
        let spec =
            tasklevel_task::chain_spec_with(config.feature_set, &config.bounds, &config.strategies);
        let n = spec.stages.len();
        Ok(Self {
            spec,
            config,
            models: vec![None; n],
            past: BTreeMap::new(),
        })
    }

    /// Version of stage `n`'s model (0 when none).
    pub fn version(&self, n: usize) -> u64 {
        self.models
            .get(n)
            .and_then(|m| m.as_ref())
            .map_or(0, |m| m.version)
    }

    /// Takes a model update (already checksum-verified by the bus). Returns whether it
    /// replaced the stage's model; an update that does not fit the task is refused with
    /// an error naming why, and the current model stays.
    pub fn accept_model(&mut self, header: &ModelUpdate, bytes: &[u8]) -> Result<bool> {
        let n = header.header.stage as usize;
        let Some(stage) = self.spec.stages.get(n) else {
            bail!(
                "model update for stage {n}, the chain has {}",
                self.spec.stages.len()
            );
        };
        let (want_in, want_out) = stage.model_dims();
        if header.input_dim as usize != want_in || header.output_dim as usize != want_out {
            bail!(
                "model update for stage {n} has dims {}→{}, the task needs {want_in}→{want_out}",
                header.input_dim,
                header.output_dim
            );
        }
        // Version 0 is a model of an earlier run's samples only (model reuse): news
        // when the stage has none.
        if self.models[n]
            .as_ref()
            .is_some_and(|m| header.version <= m.version)
        {
            return Ok(false);
        }
        let mut decoded = AnyModel::from_bytes(bytes)
            .with_context(|| format!("decoding stage {n} model version {}", header.version))?;
        decoded.set_prediction_precision(self.config.precision);
        let samples = decoded.num_samples() as u64;
        let model: Arc<dyn StochasticModel> = match decoded {
            AnyModel::Nn(m) => Arc::new(*m),
            AnyModel::Lwr(m) => Arc::new(m),
        };
        if model.input_dim() != want_in || model.output_dim() != want_out {
            bail!(
                "stage {n} model decodes to {}→{}, the task needs {want_in}→{want_out}",
                model.input_dim(),
                model.output_dim()
            );
        }
        // The chain sees the whole next state: the learned part and what the stage
        // carries through from its input.
        let model: Arc<dyn StochasticModel> = Arc::new(
            CarriedModel::new(
                model,
                stage.output_dim,
                stage.learned.clone(),
                stage.carried.clone(),
            )
            .with_context(|| format!("stage {n}: the carried components"))?,
        );
        self.models[n] = Some(StageModel {
            version: header.version,
            samples,
            model,
        });
        Ok(true)
    }

    /// Takes a model checkpoint of stage `n` (the bytes of a `models/stage-<n>.model`
    /// file, whole: written atomically by the learner) as [`accept_model`](Self::accept_model)
    /// takes an update, its version the samples it holds.
    pub fn accept_checkpoint(&mut self, n: usize, bytes: &[u8]) -> Result<bool> {
        let decoded = AnyModel::from_bytes(bytes).context("decoding the checkpoint")?;
        let m = decoded.as_model();
        let header = ModelUpdate {
            header: tasklevel_msgs::Header::new(0, 0, 0, n as u32, 0.0),
            version: decoded.num_samples() as u64,
            input_dim: m.input_dim() as u32,
            output_dim: m.output_dim() as u32,
            payload_len: bytes.len() as u64,
            ..Default::default()
        };
        self.accept_model(&header, bytes)
    }

    /// Remembers a finished episode's return and actions (starting points later), and
    /// returns it as the memory journal stores it.
    pub fn accept_episode(&mut self, s: &EpisodeSummary) -> PastEpisode {
        let e = PastEpisode {
            source: s.header.source,
            episode: s.header.episode,
            episode_return: s.episode_return,
            outcome: Outcome {
                poured: s.poured,
                spilled: s.spilled,
                reward: Reward::from_params(s.reward_params.as_slice()).unwrap_or_default(),
            },
            actions: (0..self.spec.stages.len())
                .map(|n| s.actions.get(n).map(|a| a.as_slice().to_vec()))
                .collect(),
            strategy: Strategy::from_index(s.strategy as usize).unwrap_or_default(),
            initial_state: s.initial_state.as_slice().to_vec(),
            predicted_return: (s.exploratory_stages == 0
                && s.aborted == 0
                && s.branches_planned & (1 << s.strategy) != 0)
                .then(|| s.branch_returns.get(s.strategy as usize).copied())
                .flatten()
                .filter(|r| r.is_finite()),
        };
        self.remember(&e);
        e
    }

    /// Remembers a past episode (from a summary, or from the memory journal).
    pub fn remember(&mut self, e: &PastEpisode) {
        let actions: Actions = (0..self.spec.stages.len())
            .map(|n| {
                let a = e.actions.get(n).and_then(|a| a.as_deref()).unwrap_or(&[]);
                (self.spec.stages[n].action_dim > 0 && a.len() == self.spec.stages[n].action_dim)
                    .then(|| DVector::from_column_slice(a))
            })
            .collect();
        self.past.insert(
            (e.source, e.episode),
            Past {
                ret: e.episode_return,
                outcome: e.outcome,
                actions,
                strategy: e.strategy,
                x0: e.initial_state.clone(),
                predicted: e.predicted_return,
            },
        );
    }

    /// How much better the returns of the last [`CALIBRATION_EPISODES`] planned episodes
    /// of `strategy` were than the models predicted for them (mean of return − predicted;
    /// positive: the branch's models are pessimistic). `None` with fewer than
    /// [`MIN_CALIBRATION_EPISODES`] of them.
    pub fn branch_bias(&self, strategy: Strategy) -> Option<f64> {
        let mut mine: Vec<(&(u32, u64), f64)> = self
            .past
            .iter()
            .filter(|(_, p)| p.strategy == strategy)
            .filter_map(|(k, p)| p.predicted.map(|pred| (k, p.ret - pred)))
            .collect();
        if mine.len() < MIN_CALIBRATION_EPISODES {
            return None;
        }
        // The newest by episode (senders interleave; their episode numbers are one run's).
        mine.sort_by_key(|(k, _)| (k.1, k.0));
        let recent = &mine[mine.len().saturating_sub(CALIBRATION_EPISODES)..];
        Some(recent.iter().map(|(_, d)| d).sum::<f64>() / recent.len() as f64)
    }

    /// Whether the summary of `source`'s `episode` was taken in.
    pub fn remembers(&self, source: u32, episode: u64) -> bool {
        self.past.contains_key(&(source, episode))
    }

    /// Episodes remembered.
    pub fn past_episodes(&self) -> usize {
        self.past.len()
    }

    /// Lock-step: does the planner hold models trained on every sample the requester has
    /// sent, and the summary of the requester's previous episode? Only the models the
    /// plan uses count (stages from the request's on): a plan at stage n reads no model of
    /// an earlier stage, so waiting for it would change nothing but the time (the
    /// learner trains the grasp model while the move is planned).
    pub fn ready(&self, req: &PlanRequest) -> bool {
        if !self.lock_step(req) {
            return true;
        }
        let n = req.header.stage as usize;
        let models_ready = self.branches(req).iter().all(|b| {
            b.ids
                .iter()
                .skip(n)
                .all(|&id| id >= MAX_STAGES || self.version(id) >= req.samples_sent[id])
        });
        let e = req.header.episode;
        models_ready && (e == 0 || self.remembers(req.header.source, e - 1))
    }

    /// Whether `req` is answered in lock-step.
    pub fn lock_step(&self, req: &PlanRequest) -> bool {
        self.config.lock_step || req.flags & PLAN_FLAG_LOCK_STEP != 0
    }

    /// The branches of the task `req` allows (its `strategies`; none set: tipping), in
    /// strategy order.
    pub fn branches(&self, req: &PlanRequest) -> Vec<Branch> {
        let allowed = match req.strategies {
            0 => 1 << Strategy::Tip.index(),
            mask => mask,
        };
        self.spec
            .strategies
            .iter()
            .filter(|s| allowed & (1 << s.index()) != 0)
            .filter_map(|&strategy| {
                let ids = self.spec.branch(strategy)?;
                Some(Branch { strategy, ids })
            })
            .collect()
    }

    fn check_request(&self, req: &PlanRequest) -> Result<()> {
        let n = req.header.stage as usize;
        if req.num_stages as usize != NUM_SUBPROCESSES || n >= NUM_SUBPROCESSES {
            bail!(
                "request says stage {n} of {} stages, the task's chain has {NUM_SUBPROCESSES}",
                req.num_stages,
            );
        }
        if self.branches(req).is_empty() {
            let names = |mask: u8| {
                Strategy::ALL
                    .iter()
                    .filter(|s| mask & (1 << s.index()) != 0)
                    .map(|s| s.name())
                    .collect::<Vec<_>>()
            };
            bail!(
                "the request allows the strategies {:?}, the planner's task has {:?}",
                names(req.strategies),
                self.spec
                    .strategies
                    .iter()
                    .map(|s| s.name())
                    .collect::<Vec<_>>()
            );
        }
        let want = self.spec.state_dims[n];
        if req.state.as_slice().len() != want {
            bail!(
                "state of stage {n} has {} values, the {} feature set has {want}",
                req.state.as_slice().len(),
                self.spec.feature_set
            );
        }
        let x0 = req.initial_state.as_slice().len();
        if x0 != 0 && x0 != self.spec.state_dims[0] {
            bail!(
                "the request's x0 has {x0} values, the {} feature set has {}",
                self.spec.feature_set,
                self.spec.state_dims[0]
            );
        }
        Reward::from_params(req.reward_params.as_slice())
            .map_err(|e| anyhow::anyhow!("reward parameters: {e}"))?;
        Ok(())
    }

    /// The request's reward (its parameters are checked by `check_request`).
    fn reward(req: &PlanRequest) -> Reward {
        Reward::from_params(req.reward_params.as_slice()).unwrap_or_default()
    }

    /// Is every stage from `n` on of every branch of the task predictable (enough
    /// samples, trained)?
    pub fn predictable_from(&self, n: usize) -> bool {
        self.spec.strategies.iter().all(|&strategy| {
            self.spec
                .branch(strategy)
                .is_some_and(|ids| self.branch_predictable(&Branch { strategy, ids }, n))
        })
    }

    /// Is every stage from `n` on of branch `b` predictable?
    fn branch_predictable(&self, b: &Branch, n: usize) -> bool {
        b.ids.iter().skip(n).all(|&k| {
            self.models[k]
                .as_ref()
                // Samples the model learned from, an earlier run's (model reuse) included:
                // a reused model predicts from the first episode.
                .is_some_and(|m| m.samples >= self.config.min_samples && m.model.is_predictable())
        })
    }

    fn bounds(&self, n: usize) -> Result<Option<Bounds>> {
        let s = &self.spec.stages[n];
        if s.action_dim == 0 {
            return Ok(None);
        }
        Bounds::new(s.action_lower.clone(), s.action_upper.clone())
            .map(Some)
            .map_err(|e| anyhow::anyhow!("bounds of stage {n}: {e}"))
    }

    /// The chain of the models held on the task's first branch (tipping when it has it),
    /// with the bounds, action noise and `reward` of the planner's task.
    pub fn chain(&self, reward: &Reward) -> Result<Chain> {
        let strategy = self.spec.strategies[0];
        let ids = self
            .spec
            .branch(strategy)
            .context("the task has no branch of its first strategy")?;
        self.chain_for(&Branch { strategy, ids }, reward)
    }

    /// The chain of the models held on branch `branch`, with the bounds, action noise and
    /// `reward` of the planner's task (what every plan is judged on).
    pub fn chain_for(&self, branch: &Branch, reward: &Reward) -> Result<Chain> {
        let mut b = Chain::builder(self.spec.state_dims.clone());
        for (n, &id) in branch.ids.iter().enumerate() {
            if let Some(m) = &self.models[id] {
                b = b.model(n, m.model.clone());
            }
            if let Some(bounds) = self.bounds(id)? {
                b = b.action(n, bounds);
                if let Some(&sub) = SubProcess::ALL.get(id) {
                    b = b.action_noise(n, self.config.action_noise.of(sub));
                }
            }
        }
        b = b.reward(self.spec.reward_stage, Arc::new(end_reward(reward)?));
        b.build()
            .map_err(|e| anyhow::anyhow!("building the chain: {e}"))
    }

    /// The context distances of every past episode on one of `branches` with actions for
    /// the stages from `n` on, to the request's x0: `(largest component difference,
    /// Euclidean distance, the past episode, its actions by position, its branch)` in
    /// units of each component's spread over the past episodes' contexts.
    #[allow(clippy::type_complexity)]
    fn context_neighbours(
        &self,
        req: &PlanRequest,
        branches: &[Branch],
    ) -> Vec<(f64, f64, &Past, Actions, Branch)> {
        let n = req.header.stage as usize;
        let x0 = req.initial_state.as_slice();
        let scales = context_scales(self.past.values().map(|p| p.x0.as_slice()), x0.len());
        self.past
            .values()
            .filter_map(|p| {
                branches
                    .iter()
                    .find_map(|b| Some((p, p.on_branch(b, n, &self.spec)?, *b)))
            })
            .map(|(p, by_position, b)| {
                let (mut largest, mut sq) = (0.0f64, 0.0);
                for d in scaled_differences(x0, &p.x0, &scales) {
                    largest = largest.max(d);
                    sq += d * d;
                }
                (largest, sq.sqrt(), p, by_position, b)
            })
            .collect()
    }

    /// The best past episode on branch `branch` (highest score under the request's
    /// weights) among those whose context matches the request's within
    /// `keep_best_context_tolerance`, with its actions by position and the models' J,
    /// expected return and spread for them from `state` at stage `n`; `None` without one.
    #[allow(clippy::type_complexity)]
    fn incumbent(
        &self,
        chain: &Chain,
        branch: &Branch,
        req: &PlanRequest,
        eval: EvalConfig,
    ) -> Result<Option<(Actions, f64, f64, f64)>> {
        let n = req.header.stage as usize;
        let weights = Self::reward(req).weights;
        let tolerance = self.config.keep_best_context_tolerance;
        let Some((_, _, _, actions, _)) = self
            .context_neighbours(req, std::slice::from_ref(branch))
            .into_iter()
            .filter(|(largest, ..)| *largest <= tolerance)
            .max_by(|a, b| a.2.score(weights).total_cmp(&b.2.score(weights)))
        else {
            return Ok(None);
        };
        let actions = &actions;
        let ev = Evaluator::new(chain, n, req.state.as_slice(), eval)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let p = ev.pack(actions).map_err(|e| anyhow::anyhow!("{e}"))?;
        let e = ev
            .evaluate(&DMatrix::from_column_slice(p.len(), 1, p.as_slice()))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if !e.value[0].is_finite() {
            return Ok(None);
        }
        Ok(Some((
            actions.clone(),
            e.value[0],
            e.expected_return[0],
            e.spread[0],
        )))
    }

    /// The nearest-context baseline: of the [`NEAREST_CONTEXTS`] past episodes (on one
    /// of `branches`) whose contexts are nearest the request's, the one that did best
    /// with its score; no model is asked. `None` without a past episode.
    fn nearest_context(&self, req: &PlanRequest, branches: &[Branch]) -> Option<(&Past, f64)> {
        let weights = Self::reward(req).weights;
        let mut near = self.context_neighbours(req, branches);
        near.sort_by(|a, b| a.1.total_cmp(&b.1));
        near.truncate(NEAREST_CONTEXTS);
        near.into_iter()
            .map(|(_, _, p, ..)| (p, p.score(weights)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// The best past episodes' actions on branch `b` (by their score under `weights`;
    /// by position, those with every action from stage `n` on), as starting points: the
    /// optimiser judges them by the models from the current state, as every other start.
    fn warm_starts(&self, weights: RewardWeights, b: &Branch, n: usize) -> Vec<Actions> {
        let mut v: Vec<(f64, Actions)> = self
            .past
            .values()
            .filter_map(|p| Some((p.score(weights), p.on_branch(b, n, &self.spec)?)))
            .collect();
        v.sort_by(|a, b| b.0.total_cmp(&a.0));
        v.into_iter()
            .take(self.config.past_starts)
            .map(|(_, a)| a)
            .collect()
    }

    /// Answers `req`. `timed_out`: lock-step waiting ran out.
    pub fn answer(&self, req: &PlanRequest, timed_out: bool) -> PlanResponse {
        let n = req.header.stage as usize;
        let mut resp = PlanResponse::answering(req, self.spec.stages.len() as u32);
        for (k, v) in resp
            .model_versions
            .iter_mut()
            .enumerate()
            .take(self.spec.stages.len())
        {
            *v = self.version(k);
        }
        if timed_out {
            resp.flags |= PLAN_RESP_TIMED_OUT;
        }
        if let Err(e) = self.check_request(req) {
            tracing::warn!(episode = req.header.episode, stage = n, error = %e, "invalid plan request");
            resp.flags |= PLAN_RESP_INVALID_REQUEST;
            return resp;
        }
        let branches = self.branches(req);
        let explore_all = req.flags & PLAN_FLAG_EXPLORE != 0
            || self.no_success_yet(req.header.episode)
            || self.config.method == PlanMethod::Nearest
                && (self.past.len() as u64) < self.config.min_samples;
        // A branch whose models cannot predict yet is explored before any is planned on:
        // a strategy the planner never tried would otherwise never be tried.
        let unexplored: Vec<Branch> = if self.config.method == PlanMethod::Nearest {
            Vec::new()
        } else {
            branches
                .iter()
                .filter(|b| !self.branch_predictable(b, n))
                .copied()
                .collect()
        };
        let explored = if explore_all { &branches } else { &unexplored };
        let result = if !explored.is_empty() {
            self.explore(req, &pick(explored, req.seed), &mut resp)
        } else if self.config.method == PlanMethod::Nearest {
            self.replay_nearest(req, &branches, &mut resp)
        } else {
            self.optimise(req, &branches, &mut resp)
        };
        if let Err(e) = result {
            // Numerical failure of planning: fall back to exploration, say so.
            tracing::warn!(episode = req.header.episode, stage = n, error = %e, "planning failed; exploring");
            resp.flags &= !PLAN_RESP_EXPLORATORY;
            resp.branches_planned = 0;
            if let Err(e) = self.explore(req, &pick(&branches, req.seed), &mut resp) {
                tracing::warn!(error = %e, "exploration failed too");
                resp.flags |= PLAN_RESP_INVALID_REQUEST;
            }
        }
        resp
    }

    /// With `explore_until_poured` set: is episode `episode` still within the
    /// exploration budget with no past episode that poured that fraction of its target?
    pub fn no_success_yet(&self, episode: u64) -> bool {
        let Some(fraction) = self.config.explore_until_poured else {
            return false;
        };
        episode < self.config.max_exploration_episodes
            && self
                .past
                .values()
                .all(|p| p.outcome.poured < fraction * p.outcome.reward.target)
    }

    /// Answers with the nearest-context baseline's actions (see
    /// [`nearest_context`](Self::nearest_context)); its "prediction" is the return that
    /// episode got.
    fn replay_nearest(
        &self,
        req: &PlanRequest,
        branches: &[Branch],
        resp: &mut PlanResponse,
    ) -> Result<()> {
        let n = req.header.stage as usize;
        let Some((past, score)) = self.nearest_context(req, branches) else {
            bail!("no past episode to take the actions of");
        };
        let branch = branches
            .iter()
            .find(|b| b.strategy == past.strategy)
            .context("the past episode's strategy is not allowed")?;
        for &k in branch.ids.iter().skip(n) {
            if let Some(a) = past.actions.get(k).and_then(Option::as_ref) {
                resp.actions[k] = ActionVec::from_slice(a.as_slice()).context("action too long")?;
            }
        }
        resp.strategy = past.strategy.index() as u8;
        resp.flags |= PLAN_RESP_REPLAYED;
        resp.expected_return = score;
        resp.planned_return = score;
        resp.return_std = 0.0;
        Ok(())
    }

    /// Uniform actions in bounds for the stages of branch `b` from `n` on, by
    /// sub-process id.
    fn uniform_actions(&self, b: &Branch, n: usize, rng: &mut StdRng) -> Vec<Option<Vec<f64>>> {
        let mut actions = vec![None; self.spec.stages.len()];
        for (p, &k) in b.ids.iter().enumerate() {
            let s = &self.spec.stages[k];
            if p >= n && s.action_dim > 0 {
                actions[k] = Some(
                    s.action_lower
                        .iter()
                        .zip(&s.action_upper)
                        .map(|(&l, &h)| l + (h - l) * rng.random::<f64>())
                        .collect(),
                );
            }
        }
        actions
    }

    /// Smallest bound-normalised distance of `cand` (by sub-process id) to the actions
    /// of any past episode of strategy `strategy`; infinite without one.
    fn distance_to_past(&self, strategy: Strategy, cand: &[Option<Vec<f64>>]) -> f64 {
        let mut best = f64::INFINITY;
        for past in self.past.values().filter(|p| p.strategy == strategy) {
            let past = &past.actions;
            let mut d2 = 0.0;
            for (k, a) in cand.iter().enumerate() {
                let (Some(a), Some(Some(p))) = (a, past.get(k)) else {
                    continue;
                };
                let s = &self.spec.stages[k];
                for (i, &v) in a.iter().enumerate() {
                    let span = s.action_upper[i] - s.action_lower[i];
                    d2 += ((v - p[i]) / span).powi(2);
                }
            }
            best = best.min(d2.sqrt());
        }
        best
    }

    /// Exploratory actions on branch `b`: uniform in the bounds, or the most distant of
    /// 256 uniform candidates from the past episodes of its strategy (space-filling).
    fn explore(&self, req: &PlanRequest, b: &Branch, resp: &mut PlanResponse) -> Result<()> {
        const CANDIDATES: usize = 256;
        let n = req.header.stage as usize;
        let mut rng = StdRng::seed_from_u64(req.seed as u64 ^ 0x9e37_79b9_7f4a_7c15);
        let mut actions = self.uniform_actions(b, n, &mut rng);
        if self.config.exploration == Exploration::SpaceFilling && !self.past.is_empty() {
            let mut best = self.distance_to_past(b.strategy, &actions);
            for _ in 1..CANDIDATES {
                let cand = self.uniform_actions(b, n, &mut rng);
                let d = self.distance_to_past(b.strategy, &cand);
                if d > best {
                    (best, actions) = (d, cand);
                }
            }
        }
        for (k, a) in actions.iter().enumerate() {
            if let Some(a) = a {
                resp.actions[k] = ActionVec::from_slice(a).context("action too long")?;
                resp.exploratory_stages |= 1 << k;
            }
        }
        resp.strategy = b.strategy.index() as u8;
        resp.flags |= PLAN_RESP_EXPLORATORY;
        resp.expected_return = 0.0;
        resp.planned_return = 0.0;
        resp.return_std = 0.0;
        Ok(())
    }

    /// The DDP configuration of a request (or of a baseline method's evaluation).
    fn ddp_config(&self, req: &PlanRequest) -> DdpConfig {
        DdpConfig {
            eval: EvalConfig {
                kappa: self.config.kappa,
                covariance: match self.config.uncertainty {
                    Uncertainty::Propagated => CovPropagation::Diagonal,
                    Uncertainty::MeanOnly => CovPropagation::MeanOnly,
                    Uncertainty::OwnError => CovPropagation::OwnError,
                },
                moment_gradients: self.config.moment_gradients,
                threads: self.config.threads,
                ..EvalConfig::default()
            },
            random_starts: self.config.random_starts,
            screening: self.config.screening,
            refine: Refinement {
                levels: self.config.refine_levels,
                width: self.config.refine_width,
            },
            max_iterations: self.config.max_iterations,
            seed: req.seed as u64,
            ..DdpConfig::default()
        }
    }

    /// The configured method's best plan on branch `b` from the request's state.
    fn plan_branch(&self, req: &PlanRequest, b: &Branch, chain: &Chain) -> Result<Plan> {
        let n = req.header.stage as usize;
        let config = self.ddp_config(req);
        let eval = config.eval;
        let warm = self.warm_starts(Self::reward(req).weights, b, n);
        let state = req.state.as_slice();
        let budget = self.config.search_budget;
        match self.config.method {
            PlanMethod::Ddp => DdpPlanner::new(config).plan(chain, n, state, &warm),
            PlanMethod::Grid => {
                let params: usize = b.ids[n..]
                    .iter()
                    .map(|&k| self.spec.stages[k].action_dim)
                    .sum();
                let per_dim = (budget as f64)
                    .powf(1.0 / params.max(1) as f64)
                    .floor()
                    .max(1.0) as usize;
                GridSearch::new(per_dim).plan(chain, n, state, eval, &[])
            }
            PlanMethod::Random => RandomSearch {
                samples: budget,
                seed: req.seed as u64,
                ..RandomSearch::default()
            }
            .plan(chain, n, state, eval, &warm),
            PlanMethod::Cem => {
                let cem = Cem::default();
                Cem {
                    iterations: budget.div_ceil(cem.population),
                    seed: req.seed as u64,
                    ..cem
                }
                .plan(chain, n, state, eval, &warm)
            }
            PlanMethod::Nearest => bail!("the nearest-context baseline has no models to optimise"),
        }
        .map_err(|e| anyhow::anyhow!("{:?} on the {} branch: {e}", self.config.method, b.strategy))
    }

    /// Plans every branch in `branches` and answers with the best (highest J), each
    /// branch's predicted return in `branch_returns`.
    fn optimise(
        &self,
        req: &PlanRequest,
        branches: &[Branch],
        resp: &mut PlanResponse,
    ) -> Result<()> {
        let n = req.header.stage as usize;
        let reward = Self::reward(req);
        let mut best: Option<(Branch, Chain, Plan)> = None;
        let mut stats = PlannerStats::default();
        // Branches are compared on their J corrected by how their models' predictions
        // have missed (when every branch has a record of it): a branch whose models are
        // more pessimistic than another's would otherwise lose where it pours better.
        let biases: Option<Vec<f64>> = (self.config.branch_calibration && branches.len() > 1)
            .then(|| {
                branches
                    .iter()
                    .map(|b| self.branch_bias(b.strategy))
                    .collect()
            })
            .flatten();
        let mut best_value = f64::NEG_INFINITY;
        for (i, b) in branches.iter().enumerate() {
            let chain = self.chain_for(b, &reward)?;
            let plan = self.plan_branch(req, b, &chain)?;
            resp.branch_returns[b.strategy.index()] = plan.expected_return;
            resp.branches_planned |= 1 << b.strategy.index();
            stats.starts += plan.stats.starts as u32;
            stats.iterations += plan.stats.iterations as u32;
            stats.evaluations += plan.stats.evaluations as u64;
            stats.plan_time_us += plan.stats.wall_time.as_micros() as u64;
            let value = plan.value + biases.as_ref().map_or(0.0, |v| v[i]);
            if best.is_none() || value > best_value {
                best_value = value;
                best = Some((*b, chain, plan));
            }
        }
        if let Some(v) = &biases {
            tracing::debug!(
                episode = req.header.episode,
                stage = n,
                biases = ?v,
                "branches compared with their models' past misses"
            );
        }
        let (branch, chain, plan) = best.context("no branch to plan")?;
        let mut answer: (Actions, f64, f64) = (
            (0..NUM_SUBPROCESSES)
                .map(|p| plan.action(p).cloned())
                .collect(),
            plan.expected_return,
            plan.spread,
        );
        resp.planned_return = plan.expected_return;
        if let Some(z) = self.config.keep_best_within_sd.filter(|z| *z > 0.0)
            && let Some(best) = self.incumbent(&chain, &branch, req, self.ddp_config(req).eval)?
            && plan.value - best.1 <= z * plan.spread
        {
            tracing::debug!(
                episode = req.header.episode,
                stage = n,
                planned = plan.value,
                incumbent = best.1,
                "replaying the best past actions of a matching context: the models cannot \
                 tell them from the plan"
            );
            answer = (best.0, best.2, best.3);
            resp.flags |= PLAN_RESP_REPLAYED;
        }
        for (p, &k) in branch.ids.iter().enumerate().skip(n) {
            if let Some(a) = answer.0.get(p).and_then(Option::as_ref) {
                resp.actions[k] = ActionVec::from_slice(a.as_slice()).context("action too long")?;
            }
        }
        resp.strategy = branch.strategy.index() as u8;
        resp.expected_return = answer.1;
        resp.return_std = answer.2;
        resp.stats = stats;
        Ok(())
    }
}

/// Planned episodes of a strategy whose prediction errors calibrate its branch, at most.
pub const CALIBRATION_EPISODES: usize = 20;

/// Planned episodes of a strategy needed before its branch is calibrated.
pub const MIN_CALIBRATION_EPISODES: usize = 5;

/// The branch of `branches` a request with `seed` explores: the only one, or one drawn
/// from the seed (a draw of its own, so a one-branch task explores as it always did).
fn pick(branches: &[Branch], seed: u32) -> Branch {
    match branches {
        [only] => *only,
        all => {
            let mut rng = StdRng::seed_from_u64(seed as u64 ^ 0x5eed_b7a0_c0ff_ee00);
            all[rng.random_range(0..all.len())]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tasklevel_ddp::Reward;
    use tasklevel_msgs::{Header, STRATEGY_SHAKE, STRATEGY_TIP};
    use tasklevel_task::ActionBounds;

    #[test]
    fn the_planner_reward_is_the_task_reward() -> Result<()> {
        let task = tasklevel_task::Reward {
            target: 0.3,
            weights: RewardWeights {
                target_weight: 50.0,
                spill_weight: 3.0,
            },
        };
        let r = end_reward(&task)?;
        for x in [[0.3, 0.0], [0.1, 0.5], [0.9, -0.2]] {
            let want = task.value(&x)?;
            let got = r.value(&x);
            assert!((want - got).abs() < 1e-12, "{x:?}: {want} vs {got}");
        }
        Ok(())
    }

    /// A state of stage `n` of the compact set: every component `v`.
    fn state(n: usize, v: f64) -> tasklevel_msgs::StateVec {
        let d = tasklevel_task::FeatureSet::Compact.dims()[n];
        tasklevel_msgs::StateVec::from_slice(&vec![v; d]).unwrap_or_default()
    }

    #[test]
    fn a_planner_restored_from_its_memory_decides_as_before() -> Result<()> {
        let config = PlannerConfig {
            explore_until_poured: Some(0.5),
            ..PlannerConfig::default()
        };
        let mut first = PlannerCore::new(config.clone())?;
        let mut summary = EpisodeSummary {
            header: Header::new(1, 0, 0, 0, 0.0),
            episode_return: -0.5,
            poured: 0.43,
            reward_params: tasklevel_msgs::FixedVec::from_slice(&[0.5]).context("target")?,
            ..Default::default()
        };
        summary.actions[0] = ActionVec::from_slice(&[0.4]).context("fits")?;
        summary.actions[1] = ActionVec::from_slice(&[-0.02, 0.09]).context("fits")?;
        let remembered = first.accept_episode(&summary);
        // Round trip through the journal's encoding.
        let line = serde_json::to_string(&remembered)?;
        let restored_episode: PastEpisode = serde_json::from_str(&line)?;
        let mut restored = PlannerCore::new(config.clone())?;
        restored.remember(&restored_episode);
        let fresh = PlannerCore::new(config)?;
        let req = PlanRequest {
            header: Header::new(1, 0, 1, 0, 0.0),
            flags: PLAN_FLAG_LOCK_STEP,
            ..Default::default()
        };
        // Episode 1 waits for episode 0's summary: the restored planner has it.
        assert!(first.ready(&req) && restored.ready(&req) && !fresh.ready(&req));
        // A success was seen, so exploration is over; a planner without memory would
        // explore again.
        let w = RewardWeights::default();
        assert!(!first.no_success_yet(1) && !restored.no_success_yet(1));
        assert!(fresh.no_success_yet(1));
        let tip = Branch {
            strategy: Strategy::Tip,
            ids: [0, 1, 2, 3],
        };
        assert_eq!(
            restored.warm_starts(w, &tip, 0),
            first.warm_starts(w, &tip, 0)
        );
        Ok(())
    }

    #[test]
    fn the_configured_action_noise_reaches_the_chain() -> Result<()> {
        let config = PlannerConfig {
            action_noise: crate::config::ActionNoise {
                grasp: 0.02,
                pour_x: 0.01,
                pour_z: 0.0,
            },
            ..PlannerConfig::default()
        };
        let chain = PlannerCore::new(config)?.chain(&tasklevel_task::Reward::default())?;
        let sd = |n: usize| chain.action_noise(n).map(|v| v.as_slice().to_vec());
        assert_eq!(sd(0), Some(vec![0.02]));
        assert_eq!(sd(1), Some(vec![0.01, 0.0]));
        assert_eq!((sd(2), sd(3)), (None, None));
        let exact =
            PlannerCore::new(PlannerConfig::default())?.chain(&tasklevel_task::Reward::default())?;
        assert!((0..4).all(|n| exact.action_noise(n).is_none()));
        Ok(())
    }

    #[test]
    fn a_stage_without_model_gets_an_exploratory_answer_in_bounds() -> Result<()> {
        let core = PlannerCore::new(PlannerConfig::default())?;
        let req = PlanRequest {
            header: Header::new(0, 0, 0, 0, 0.0),
            state: state(0, 0.1),
            num_stages: 4,
            seed: 5,
            ..Default::default()
        };
        let resp = core.answer(&req, false);
        assert_ne!(resp.flags & PLAN_RESP_EXPLORATORY, 0);
        assert_eq!(resp.exploratory_stages, 0b11);
        let bounds = ActionBounds::default();
        for (k, sub) in [
            (0, tasklevel_task::SubProcess::Grasp),
            (1, tasklevel_task::SubProcess::MoveToPour),
        ] {
            bounds.check(sub, resp.actions[k].as_slice())?;
        }
        // Same seed, same answer; another seed, another answer.
        assert_eq!(core.answer(&req, false).actions, resp.actions);
        let other = PlanRequest { seed: 6, ..req };
        assert_ne!(core.answer(&other, false).actions, resp.actions);
        Ok(())
    }

    /// A linear chain whose best actions with the default bounds are grasp 1 and
    /// pour_x 0.1 (the maps give the learned components; the context is carried): grasp
    /// height a0; displacement 0 and lip (a1); x3's flow (0.3 + 2·lip_x, 0.5 −
    /// 0.5·grasp, 0, 0); x4 = (x3[0], x3[1]): poured 0.3 + 2·pour_x, spill 0.5 −
    /// 0.5·grasp.
    type StageMap = fn(&[f64]) -> Vec<f64>;

    /// LWR stage models fitted to `maps` (the learned components of each next state)
    /// on `samples` inputs uniform in `range`.
    fn feed_chain(
        core: &mut PlannerCore,
        maps: [StageMap; 4],
        seed: u64,
        samples: u32,
        range: std::ops::Range<f64>,
    ) -> Result<()> {
        let mut rng = StdRng::seed_from_u64(seed);
        for (n, map) in maps.iter().enumerate() {
            let (din, dout) = core.spec.stages[n].model_dims();
            let mut m =
                tasklevel_models::Lwr::new(din, dout, tasklevel_models::LwrConfig::default())?;
            for _ in 0..samples {
                let x: Vec<f64> = (0..din).map(|_| rng.random_range(range.clone())).collect();
                tasklevel_models::OnlineModel::update(&mut m, &x, &map(&x))?;
            }
            let header = ModelUpdate {
                header: Header::new(0, 0, 0, n as u32, 0.0),
                version: u64::from(samples),
                input_dim: din as u32,
                output_dim: dout as u32,
                ..Default::default()
            };
            assert!(core.accept_model(&header, &m.to_bytes()?)?);
        }
        Ok(())
    }

    /// A linear chain whose optimum is grasp 1, pour_x 0.1 (x4 = (1, 0)): x2's lip x
    /// (x2[2]) sets the amount per target, its grasp height (x2[4]) the spill.
    fn feed_linear_chain(core: &mut PlannerCore) -> Result<()> {
        let maps: [StageMap; 4] = [
            |x| vec![x[10]],
            |x| vec![0.0, 0.0, x[11], x[12]],
            |x| vec![0.8 + 2.0 * x[2], 0.5 - 0.5 * x[4], 0.0],
            |x| vec![x[0], x[1]],
        ];
        feed_chain(core, maps, 11, 30, -0.2..1.0)
    }

    fn inside(b: &ActionBounds, resp: &PlanResponse) -> bool {
        use tasklevel_task::SubProcess::{Grasp, MoveToPour};
        b.check(Grasp, resp.actions[0].as_slice()).is_ok()
            && b.check(MoveToPour, resp.actions[1].as_slice()).is_ok()
    }

    #[test]
    fn plans_stay_inside_the_configured_bounds() -> Result<()> {
        let narrow = ActionBounds {
            grasp: [0.2, 0.6],
            pour_x: [-0.05, 0.02],
            pour_z: [0.05, 0.08],
            ..ActionBounds::default()
        };
        let config = PlannerConfig {
            bounds: narrow.clone(),
            ..PlannerConfig::default()
        };
        let req = |seed: u32| PlanRequest {
            header: Header::new(0, 0, 0, 0, 0.0),
            state: state(0, 0.3),
            num_stages: 4,
            seed,
            ..Default::default()
        };
        let mut core = PlannerCore::new(config)?;
        assert_eq!(core.spec.stages[1].action_upper, vec![0.02, 0.08]);
        for seed in 0..50 {
            let resp = core.answer(&req(seed), false);
            assert_ne!(resp.flags & PLAN_RESP_EXPLORATORY, 0);
            assert!(inside(&narrow, &resp), "exploratory {:?}", resp.actions);
        }
        feed_linear_chain(&mut core)?;
        let mut wide = PlannerCore::new(PlannerConfig::default())?;
        feed_linear_chain(&mut wide)?;
        for seed in 0..3 {
            let resp = core.answer(&req(seed), false);
            assert_eq!(resp.flags & PLAN_RESP_EXPLORATORY, 0, "planned");
            assert!(inside(&narrow, &resp), "DDP {:?}", resp.actions);
            // the optimum sits on the narrowed box's corner ...
            let (g, x) = (resp.actions[0].as_slice()[0], resp.actions[1].as_slice()[0]);
            assert!(g > 0.59 && x > 0.019, "grasp {g}, pour_x {x}");
            // ... and outside it when the default bounds apply
            let free = wide.answer(&req(seed), false);
            assert_eq!(free.flags & PLAN_RESP_EXPLORATORY, 0);
            assert!(!inside(&narrow, &free), "default bounds {:?}", free.actions);
        }
        Ok(())
    }

    #[test]
    fn every_plan_method_finds_the_linear_chains_optimum_inside_the_bounds() -> Result<()> {
        // The linear chain's optimum is grasp 1, pour_x 0.1 (see the test of kept actions).
        for method in [
            PlanMethod::Ddp,
            PlanMethod::Grid,
            PlanMethod::Random,
            PlanMethod::Cem,
        ] {
            let mut core = PlannerCore::new(PlannerConfig {
                method,
                ..PlannerConfig::default()
            })?;
            feed_linear_chain(&mut core)?;
            let resp = core.answer(&request(0, 7)?, false);
            assert_eq!(resp.flags & PLAN_RESP_EXPLORATORY, 0, "{method:?} planned");
            assert!(
                inside(&ActionBounds::default(), &resp),
                "{method:?}: {:?}",
                resp.actions
            );
            let (g, x) = (resp.actions[0].as_slice()[0], resp.actions[1].as_slice()[0]);
            assert!(g > 0.9 && x > 0.08, "{method:?}: grasp {g}, pour_x {x}");
        }
        Ok(())
    }

    #[test]
    fn lock_step_waits_only_for_the_models_the_plan_uses() -> Result<()> {
        let mut core = PlannerCore::new(PlannerConfig::default())?;
        feed_linear_chain(&mut core)?;
        let at = |stage: u32, sent: [u64; 4]| -> Result<PlanRequest> {
            let mut req = PlanRequest {
                header: Header::new(0, 0, 0, stage, 0.0),
                flags: PLAN_FLAG_LOCK_STEP,
                num_stages: 4,
                seed: 3,
                ..Default::default()
            };
            req.state = state(stage as usize, 0.3);
            req.samples_sent[..4].copy_from_slice(&sent);
            Ok(req)
        };
        // Every model holds 30 samples; the grasp model is one behind what was sent.
        assert!(core.ready(&at(1, [31, 30, 30, 30])?));
        assert!(!core.ready(&at(0, [31, 30, 30, 30])?));
        assert!(!core.ready(&at(1, [30, 31, 30, 30])?));
        assert!(!core.ready(&at(1, [30, 30, 30, 31])?));
        // The oracle: the plan at stage 1 is the same whatever grasp model is held.
        let before = core.answer(&at(1, [31, 30, 30, 30])?, false);
        let (din, dout) = core.spec.stages[0].model_dims();
        let mut other =
            tasklevel_models::Lwr::new(din, dout, tasklevel_models::LwrConfig::default())?;
        let mut rng = StdRng::seed_from_u64(5);
        for _ in 0..31 {
            let x: Vec<f64> = (0..din).map(|_| rng.random_range(0.0..2.0)).collect();
            let y: Vec<f64> = x[..dout].iter().map(|v| 0.5 * v - 0.1).collect();
            tasklevel_models::OnlineModel::update(&mut other, &x, &y)?;
        }
        let header = ModelUpdate {
            header: Header::new(0, 0, 0, 0, 0.0),
            version: 31,
            input_dim: din as u32,
            output_dim: dout as u32,
            ..Default::default()
        };
        assert!(core.accept_model(&header, &other.to_bytes()?)?);
        assert!(core.ready(&at(0, [31, 30, 30, 30])?));
        let after = core.answer(&at(1, [31, 30, 30, 30])?, false);
        assert_eq!(before.flags & PLAN_RESP_EXPLORATORY, 0, "planned");
        assert_eq!(before.actions, after.actions);
        assert_eq!(before.expected_return, after.expected_return);
        // ... while the plan at stage 0 reads it.
        let mut unchanged = PlannerCore::new(PlannerConfig::default())?;
        feed_linear_chain(&mut unchanged)?;
        let req0 = at(0, [30, 30, 30, 30])?;
        assert_ne!(
            core.answer(&req0, false).expected_return,
            unchanged.answer(&req0, false).expected_return
        );
        Ok(())
    }

    #[test]
    fn the_precision_key_sets_the_decoded_networks_prediction_products() -> Result<()> {
        let mut f64_core = PlannerCore::new(PlannerConfig::default())?;
        let mut f32_core = PlannerCore::new(PlannerConfig {
            precision: tasklevel_models::Precision::F32,
            ..PlannerConfig::default()
        })?;
        // Flow to amounts: a stage that carries nothing, so the chain's model is the net.
        let (din, dout) = f64_core.spec.stages[3].model_dims();
        let mut cfg = tasklevel_models::NnConfig::fast(3);
        cfg.hidden = vec![32, 32];
        let mut nn = tasklevel_models::StochasticNn::new(din, dout, cfg)?;
        let mut rng = StdRng::seed_from_u64(4);
        for _ in 0..20 {
            let x: Vec<f64> = (0..din).map(|_| rng.random_range(0.0..1.0)).collect();
            let y: Vec<f64> = (0..dout)
                .map(|j| x[j % din].sin() + 0.1 * j as f64)
                .collect();
            tasklevel_models::OnlineModel::add_sample(&mut nn, &x, &y)?;
        }
        tasklevel_models::OnlineModel::retrain(&mut nn)?;
        let header = ModelUpdate {
            header: Header::new(0, 0, 0, 3, 0.0),
            version: 20,
            input_dim: din as u32,
            output_dim: dout as u32,
            ..Default::default()
        };
        let bytes = nn.to_bytes()?;
        assert!(f64_core.accept_model(&header, &bytes)?);
        assert!(f32_core.accept_model(&header, &bytes)?);
        let input =
            tasklevel_models::GaussianBatch::deterministic(DMatrix::from_fn(din, 5, |i, j| {
                0.1 * (i + j) as f64
            }));
        let predict = |core: &PlannerCore| -> Result<DMatrix<f64>> {
            let m = core.models[3].as_ref().context("stage 3 model")?;
            Ok(m.model.predict(&input)?.mean)
        };
        let (p64, p32) = (predict(&f64_core)?, predict(&f32_core)?);
        // f64: the sender's network exactly; f32: the same to ~1e-7, not the same bits.
        assert_eq!(
            p64,
            tasklevel_models::StochasticModel::predict(&nn, &input)?.mean
        );
        let rel = (&p32 - &p64).norm() / p64.norm();
        assert!(rel > 0.0 && rel < 1e-6, "f32 against f64: {rel:e}");
        Ok(())
    }

    fn past_episode(episode: u64, ret: f64, a0: f64, a1: [f64; 2]) -> Result<EpisodeSummary> {
        past_episode_in(state(0, 0.3), episode, ret, a0, a1)
    }

    /// A past episode that started in `x0`.
    fn past_episode_in(
        x0: tasklevel_msgs::StateVec,
        episode: u64,
        ret: f64,
        a0: f64,
        a1: [f64; 2],
    ) -> Result<EpisodeSummary> {
        let mut s = EpisodeSummary {
            header: Header::new(0, 0, episode, 0, 0.0),
            episode_return: ret,
            initial_state: x0,
            ..Default::default()
        };
        s.actions[0] = ActionVec::from_slice(&[a0]).context("a0")?;
        s.actions[1] = ActionVec::from_slice(&a1).context("a1")?;
        Ok(s)
    }

    fn request(episode: u64, seed: u32) -> Result<PlanRequest> {
        request_in(state(0, 0.3), episode, seed)
    }

    /// A request at stage 0 in `x0`.
    fn request_in(x0: tasklevel_msgs::StateVec, episode: u64, seed: u32) -> Result<PlanRequest> {
        Ok(PlanRequest {
            header: Header::new(0, 0, episode, 0, 0.0),
            state: x0,
            initial_state: x0,
            num_stages: 4,
            seed,
            ..Default::default()
        })
    }

    #[test]
    fn past_episodes_are_ranked_by_their_own_task_weighed_as_asked() -> Result<()> {
        let mut core = PlannerCore::new(PlannerConfig {
            past_starts: 1,
            ..PlannerConfig::default()
        })?;
        // Episode 0 asked for 0.5 and poured 0.45 (return -0.25); episode 1 asked for
        // 0.3, poured it and spilled 4 % (return -0.16).
        for (e, ret, target, poured, spilled, a0) in [
            (0, -0.25, 0.5, 0.45, 0.0, 0.2),
            (1, -0.16, 0.3, 0.3, 0.04, 0.9),
        ] {
            let mut s = past_episode(e, ret, a0, [0.0, 0.08])?;
            (s.poured, s.spilled) = (poured, spilled);
            s.reward_params =
                tasklevel_msgs::FixedVec::from_slice(&tasklevel_task::Reward::new(target).params())
                    .context("reward")?;
            core.accept_episode(&s);
        }
        let first_grasp = |w: RewardWeights| -> Option<f64> {
            let tip = Branch {
                strategy: Strategy::Tip,
                ids: [0, 1, 2, 3],
            };
            core.warm_starts(w, &tip, 0)
                .first()
                .and_then(|a| a[0].as_ref())
                .map(|a| a[0])
        };
        let default = RewardWeights::default();
        let heavy_spill = RewardWeights {
            spill_weight: 4.0,
            ..default
        };
        assert_eq!(first_grasp(default), Some(0.9));
        // With spill four times as costly, the episode that spilled is the worse one
        // (-0.64 against -0.25): each is scored for its own target, weighed as asked.
        assert_eq!(first_grasp(heavy_spill), Some(0.2));
        Ok(())
    }

    #[test]
    fn the_best_past_actions_of_a_matching_context_are_kept_when_the_models_cannot_tell()
    -> Result<()> {
        // The linear chain's optimum is grasp 1, pour_x 0.1 (return 0.5 + spill 0): a past
        // episode at grasp 0.9, pour_x 0.09 is predicted slightly worse.
        let answer_with = |margin: Option<f64>, good_context: f64| -> Result<PlanResponse> {
            let mut core = PlannerCore::new(PlannerConfig {
                keep_best_within_sd: margin,
                ..PlannerConfig::default()
            })?;
            feed_linear_chain(&mut core)?;
            core.accept_episode(&past_episode(0, -3.0, 0.2, [-0.1, 0.05])?);
            core.accept_episode(&past_episode_in(
                state(0, good_context),
                1,
                -0.1,
                0.9,
                [0.09, 0.08],
            )?);
            Ok(core.answer(&request(2, 1)?, false))
        };
        let a = |r: &PlanResponse| (r.actions[0].as_slice()[0], r.actions[1].as_slice()[0]);
        let planned = answer_with(None, 0.3)?;
        assert_eq!(
            planned.flags & (PLAN_RESP_EXPLORATORY | PLAN_RESP_REPLAYED),
            0
        );
        assert_eq!(planned.planned_return, planned.expected_return);
        let (g, x) = a(&planned);
        // (pour_x within the LWR fits' bias of the linear maps.)
        assert!(
            g > 0.99 && (x - 0.1).abs() < 0.002,
            "the optimum: grasp {g}, pour_x {x}"
        );
        // A wide margin keeps the best past episode's actions (not the worse one's),
        // says so, and keeps the plan's own prediction beside the replayed one's ...
        let kept = answer_with(Some(1e6), 0.3)?;
        assert_eq!(a(&kept), (0.9, 0.09));
        assert_ne!(kept.flags & PLAN_RESP_REPLAYED, 0);
        assert!(kept.expected_return < planned.expected_return);
        assert!((kept.planned_return - planned.expected_return).abs() < 1e-9);
        // ... only from a matching context: run elsewhere, the good episode does not
        // count, and the best of the matching ones is the other ...
        assert_eq!(a(&answer_with(Some(1e12), 0.9)?), (0.2, -0.1));
        // ... and a margin below the predicted gain does not; 0 is off.
        assert_eq!(a(&answer_with(Some(1e-9), 0.3)?), (g, x));
        assert_eq!(a(&answer_with(Some(0.0), 0.3)?), (g, x));
        Ok(())
    }

    #[test]
    fn the_nearest_context_baseline_replays_the_best_of_the_nearest_contexts() -> Result<()> {
        let mut core = PlannerCore::new(PlannerConfig {
            method: PlanMethod::Nearest,
            ..PlannerConfig::default()
        })?;
        let contexts = [
            (0.1, -1.0),
            (0.2, -0.5),
            (0.3, -3.0),
            (0.8, 0.0),
            (0.9, 0.0),
        ];
        // Context c's episode chose a0 = c, a1 = (c / 10, 0.08).
        let past = |e: usize, c: f64, ret: f64| {
            past_episode_in(state(0, c), e as u64, ret, c, [c / 10.0, 0.08])
        };
        for (e, &(c, ret)) in contexts.iter().enumerate().take(2) {
            core.accept_episode(&past(e, c, ret)?);
        }
        // Fewer past episodes than min_samples: explore.
        let resp = core.answer(&request_in(state(0, 0.25), 2, 1)?, false);
        assert_ne!(resp.flags & PLAN_RESP_EXPLORATORY, 0);
        for (e, &(c, ret)) in contexts.iter().enumerate().skip(2) {
            core.accept_episode(&past(e, c, ret)?);
        }
        // The three nearest of 0.25 are 0.2, 0.3 and 0.1; 0.2 did best of them (the far
        // contexts did better, but are not near).
        let resp = core.answer(&request_in(state(0, 0.25), 5, 1)?, false);
        assert_eq!(resp.flags & PLAN_RESP_EXPLORATORY, 0);
        assert_ne!(resp.flags & PLAN_RESP_REPLAYED, 0);
        assert_eq!(resp.actions[0].as_slice(), &[0.2]);
        assert_eq!(resp.actions[1].as_slice(), &[0.02, 0.08]);
        assert_eq!(resp.expected_return, -0.5);
        let far = core.answer(&request_in(state(0, 0.85), 5, 1)?, false);
        assert!([0.8, 0.9].contains(&far.actions[0].as_slice()[0]));
        Ok(())
    }

    /// A chain where the best pouring point depends on the context: the lip ends up at
    /// a1.x − x0[0] (a pouring point in the table frame, the receiver at x0[0]), and
    /// pours 0.3 + 2·lip_x, so the target 0.5 wants a1.x = x0[0] + 0.1.
    /// A chain whose best pouring point depends on the context: the lip lands at
    /// pour_x − receiver x, and the amount per target is 1 where the lip is at 0.1.
    fn feed_context_chain(core: &mut PlannerCore) -> Result<()> {
        let maps: [StageMap; 4] = [
            |x| vec![x[10]],
            |x| vec![0.0, 0.0, x[11] - x[0], x[12]],
            |x| vec![0.8 + 2.0 * x[2], 0.0, 0.0],
            |x| vec![x[0], x[1]],
        ];
        feed_chain(core, maps, 12, 300, -0.2..0.6)
    }

    /// x0 with the receiver at `receiver_x`, a target of 0.5 and every other context
    /// component 0.05 (inside the range the context chain was fitted on).
    fn receiver_state(receiver_x: f64) -> tasklevel_msgs::StateVec {
        let names = tasklevel_task::FeatureSet::Compact
            .feature_names(0)
            .expect("x0");
        let v: Vec<f64> = names
            .iter()
            .enumerate()
            .map(|(i, n)| match (i, n.as_str()) {
                (0, _) => receiver_x,
                (_, "target") => 0.5,
                _ => 0.05,
            })
            .collect();
        tasklevel_msgs::StateVec::from_slice(&v).expect("x0 fits")
    }

    #[test]
    fn a_context_dependent_optimum_is_found_by_the_planner_and_not_by_replay() -> Result<()> {
        let mut planner = PlannerCore::new(PlannerConfig::default())?;
        feed_context_chain(&mut planner)?;
        let mut nearest = PlannerCore::new(PlannerConfig {
            method: PlanMethod::Nearest,
            ..PlannerConfig::default()
        })?;
        // Three perfect past pours, all with the receiver at -0.1 (so a1.x = 0.0).
        for e in 0..3 {
            let past = past_episode_in(receiver_state(-0.1), e, 0.0, 0.5, [0.0, 0.08])?;
            for core in [&mut planner, &mut nearest] {
                core.accept_episode(&past);
            }
        }
        for (receiver_x, best) in [(-0.1, 0.0), (0.0, 0.1), (-0.05, 0.05)] {
            let req = request_in(receiver_state(receiver_x), 3, 4)?;
            let plan = planner.answer(&req, false);
            assert_eq!(plan.flags & (PLAN_RESP_EXPLORATORY | PLAN_RESP_REPLAYED), 0);
            let x = plan.actions[1].as_slice()[0];
            assert!(
                (x - best).abs() < 0.005,
                "receiver at {receiver_x}: planned {x}, best {best}"
            );
            let replayed = nearest.answer(&req, false).actions[1].as_slice()[0];
            assert_eq!(
                replayed, 0.0,
                "the baseline replays the only context it saw"
            );
        }
        Ok(())
    }

    #[test]
    fn space_filling_exploration_keeps_away_from_past_actions() -> Result<()> {
        let config = PlannerConfig {
            exploration: Exploration::SpaceFilling,
            ..PlannerConfig::default()
        };
        let mut filling = PlannerCore::new(config)?;
        let mut uniform = PlannerCore::new(PlannerConfig::default())?;
        // Past episodes crowd the high-x half of the action box.
        for (e, x) in [0.05, 0.1, 0.15, 0.12, 0.08].iter().enumerate() {
            for core in [&mut filling, &mut uniform] {
                core.accept_episode(&past_episode(e as u64, -25.0, 0.5, [*x, 0.08])?);
            }
        }
        let (mut near_f, mut near_u) = (0.0, 0.0);
        for seed in 0..20 {
            let req = request(5, seed)?;
            let f = filling.answer(&req, false);
            let u = uniform.answer(&req, false);
            assert_ne!(f.flags & PLAN_RESP_EXPLORATORY, 0);
            let dist = |r: &PlanResponse| {
                let a = r.actions[..4]
                    .iter()
                    .map(|a| a.as_slice().to_vec())
                    .collect::<Vec<_>>();
                let cand: Vec<Option<Vec<f64>>> = a
                    .into_iter()
                    .map(|v| (!v.is_empty()).then_some(v))
                    .collect();
                filling.distance_to_past(Strategy::Tip, &cand)
            };
            near_f += dist(&f);
            near_u += dist(&u);
            assert!(
                f.actions[1].as_slice()[0] < 0.05,
                "space filling went to {:?}",
                f.actions[1]
            );
        }
        assert!(
            near_f > 1.5 * near_u,
            "distance {near_f} vs uniform {near_u}"
        );
        Ok(())
    }

    #[test]
    fn exploration_goes_on_until_an_episode_succeeds() -> Result<()> {
        let config = PlannerConfig {
            explore_until_poured: Some(0.5),
            max_exploration_episodes: 8,
            ..PlannerConfig::default()
        };
        let mut core = PlannerCore::new(config)?;
        feed_linear_chain(&mut core)?;
        // Asked for 0.2 and poured nothing: a return of -4, and no success.
        for e in 0..4 {
            let mut s = past_episode(e, -4.0, 0.5, [0.1, 0.08])?;
            s.reward_params = tasklevel_msgs::FixedVec::from_slice(&[0.2]).context("target")?;
            core.accept_episode(&s);
        }
        let resp = core.answer(&request(4, 1)?, false);
        assert_ne!(resp.flags & PLAN_RESP_EXPLORATORY, 0, "all failed: explore");
        // The budget is bounded.
        assert_eq!(
            core.answer(&request(8, 1)?, false).flags & PLAN_RESP_EXPLORATORY,
            0
        );
        // Asked for 0.5, poured 0.3: more than half of it.
        let mut s = past_episode(4, -4.0, 0.5, [0.0, 0.08])?;
        s.poured = 0.3;
        s.reward_params = tasklevel_msgs::FixedVec::from_slice(&[0.5]).context("target")?;
        core.accept_episode(&s);
        let resp = core.answer(&request(5, 1)?, false);
        assert_eq!(resp.flags & PLAN_RESP_EXPLORATORY, 0, "a success: plan");
        Ok(())
    }

    #[test]
    fn a_request_with_wrong_dims_is_flagged_invalid() -> Result<()> {
        let core = PlannerCore::new(PlannerConfig::default())?;
        let req = PlanRequest {
            header: Header::new(0, 0, 0, 1, 0.0),
            state: tasklevel_msgs::StateVec::from_slice(&[0.1, 0.2]).context("fits")?,
            num_stages: 4,
            ..Default::default()
        };
        let resp = core.answer(&req, false);
        assert_ne!(resp.flags & PLAN_RESP_INVALID_REQUEST, 0);
        Ok(())
    }

    /// A task with both strategies whose models are fitted to `maps` by sub-process id
    /// (a missing map: no model of that sub-process yet).
    fn branching_core(maps: [Option<StageMap>; 5]) -> Result<PlannerCore> {
        let mut core = PlannerCore::new(PlannerConfig {
            strategies: Strategy::ALL.to_vec(),
            ..PlannerConfig::default()
        })?;
        let mut rng = StdRng::seed_from_u64(5);
        for (n, map) in maps.iter().enumerate() {
            let Some(map) = map else { continue };
            let (din, dout) = core.spec.stages[n].model_dims();
            let mut m =
                tasklevel_models::Lwr::new(din, dout, tasklevel_models::LwrConfig::default())?;
            for _ in 0..30 {
                let x: Vec<f64> = (0..din).map(|_| rng.random_range(-0.2..1.0)).collect();
                tasklevel_models::OnlineModel::update(&mut m, &x, &map(&x))?;
            }
            let header = ModelUpdate {
                header: Header::new(0, 0, 0, n as u32, 0.0),
                version: 30,
                input_dim: din as u32,
                output_dim: dout as u32,
                ..Default::default()
            };
            assert!(core.accept_model(&header, &m.to_bytes()?)?);
        }
        Ok(core)
    }

    /// Both branches reach the target at lip x 0.1; tipping spills 0.5 − 0.3·grasp (at
    /// least 0.2), shaking 0.3 − 25·amplitude (none at the largest amplitude, 12 mm).
    const BRANCHING: [Option<StageMap>; 5] = [
        Some(|x| vec![x[10]]),
        Some(|x| vec![0.0, 0.0, x[11], x[12]]),
        Some(|x| vec![0.8 + 2.0 * x[2], 0.5 - 0.3 * x[4], 0.0]),
        Some(|x| vec![x[0], x[1]]),
        Some(|x| vec![0.8 + 2.0 * x[2], 0.3 - 25.0 * x[13], 0.0]),
    ];

    fn allowing(mut req: PlanRequest, strategies: &[Strategy]) -> PlanRequest {
        req.strategies = Strategy::mask(strategies);
        req
    }

    #[test]
    fn the_planner_takes_the_better_branch_as_an_exhaustive_grid_over_both_does() -> Result<()> {
        let core = branching_core(BRANCHING)?;
        let req = allowing(request(0, 3)?, &Strategy::ALL);
        let resp = core.answer(&req, false);
        assert_eq!(
            resp.flags & (PLAN_RESP_EXPLORATORY | PLAN_RESP_INVALID_REQUEST),
            0
        );
        assert_eq!(resp.branches_planned, 0b11, "both branches planned");
        // The oracle: a 9-point-per-dimension grid over each branch's actions.
        let reward = tasklevel_task::Reward::default();
        let eval = core.ddp_config(&req).eval;
        let grid_best: Vec<f64> = core
            .branches(&req)
            .iter()
            .map(|b| -> Result<f64> {
                let chain = core.chain_for(b, &reward)?;
                let plan = GridSearch::new(9)
                    .plan(&chain, 0, req.state.as_slice(), eval, &[])
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                Ok(plan.expected_return)
            })
            .collect::<Result<_>>()?;
        assert!(
            grid_best[1] > grid_best[0] + 0.01,
            "shaking is better: {grid_best:?}"
        );
        assert_eq!(resp.strategy, STRATEGY_SHAKE);
        for (k, grid) in grid_best.iter().enumerate() {
            assert!(
                resp.branch_returns[k] >= grid - 0.01 * grid.abs().max(1e-3),
                "branch {k}: planned {} against the grid's {grid}",
                resp.branch_returns[k]
            );
        }
        assert_eq!(resp.expected_return, resp.branch_returns[1]);
        // Shaking's actions are the sub-process 4's, near the largest amplitude; no
        // action in tipping's flow-control slot.
        let shake = resp.actions[SubProcess::Shake.index()].as_slice();
        assert_eq!(shake.len(), 2);
        assert!(shake[0] > 0.011, "{shake:?}");
        assert!(
            resp.actions[SubProcess::FlowControl.index()]
                .as_slice()
                .is_empty()
        );
        // Re-planned after the move (stage 2, from x2): the flow control is chosen again.
        let mut at_x2 = req;
        at_x2.header.stage = 2;
        at_x2.state = state(2, 0.0);
        at_x2.state.data[2] = 0.1;
        at_x2.state.data[4] = 1.0;
        let resp2 = core.answer(&at_x2, false);
        assert_eq!(
            (resp2.strategy, resp2.branches_planned),
            (STRATEGY_SHAKE, 0b11)
        );
        assert!(resp2.actions[SubProcess::Shake.index()].as_slice()[0] > 0.011);
        Ok(())
    }

    #[test]
    fn calibrated_branches_are_compared_by_their_models_past_misses() -> Result<()> {
        let mut core = branching_core(BRANCHING)?;
        core.config.branch_calibration = true;
        let req = allowing(request(0, 3)?, &Strategy::ALL);
        let plain = core.answer(&req, false);
        assert_eq!(plain.strategy, STRATEGY_SHAKE, "shaking's J is the better");
        let gap = plain.branch_returns[1] - plain.branch_returns[0];
        assert!(gap > 0.0);
        // Tipping's models predicted `miss` less than its episodes returned, shaking's
        // exactly what they returned: until each branch has 5 such episodes nothing
        // changes, then tipping is taken for the J its record gives it.
        let miss = gap + 1.0;
        let past = |episode: u64, strategy: Strategy, predicted: f64| PastEpisode {
            source: 1,
            episode,
            episode_return: -1.0,
            actions: vec![None; 5],
            strategy,
            outcome: Outcome {
                poured: 0.5,
                spilled: 0.0,
                reward: tasklevel_task::Reward::default(),
            },
            initial_state: vec![0.0; 10],
            predicted_return: Some(predicted),
        };
        for e in 0..5 {
            core.remember(&past(2 * e, Strategy::Tip, -1.0 - miss));
            assert_eq!(
                core.answer(&req, false).strategy,
                STRATEGY_SHAKE,
                "episode {e}"
            );
            core.remember(&past(2 * e + 1, Strategy::Shake, -1.0));
        }
        assert!((core.branch_bias(Strategy::Tip).context("tip")? - miss).abs() < 1e-12);
        assert_eq!(core.branch_bias(Strategy::Shake), Some(0.0));
        let calibrated = core.answer(&req, false);
        assert_eq!(calibrated.strategy, STRATEGY_TIP);
        assert_eq!(
            calibrated.branch_returns, plain.branch_returns,
            "the branches' own predictions are as before"
        );
        // An episode without a prediction (exploratory) is no record.
        core.remember(&PastEpisode {
            predicted_return: None,
            ..past(20, Strategy::Tip, 0.0)
        });
        assert!((core.branch_bias(Strategy::Tip).context("tip")? - miss).abs() < 1e-12);
        core.config.branch_calibration = false;
        assert_eq!(core.answer(&req, false).strategy, STRATEGY_SHAKE);
        Ok(())
    }

    #[test]
    fn a_request_gets_only_the_strategies_it_allows_and_an_unknown_one_is_refused() -> Result<()> {
        let core = branching_core(BRANCHING)?;
        let tip_only = core.answer(&allowing(request(0, 3)?, &[Strategy::Tip]), false);
        assert_eq!(
            (tip_only.strategy, tip_only.branches_planned),
            (STRATEGY_TIP, 0b01)
        );
        assert!(
            tip_only.actions[SubProcess::Shake.index()]
                .as_slice()
                .is_empty()
        );
        // No bit set: tipping, as a requester from before there were two asks.
        assert_eq!(core.answer(&request(0, 3)?, false).strategy, STRATEGY_TIP);
        // A tipping-only planner refuses a request that can only shake.
        let tipper = PlannerCore::new(PlannerConfig::default())?;
        let resp = tipper.answer(&allowing(request(0, 3)?, &[Strategy::Shake]), false);
        assert_ne!(resp.flags & PLAN_RESP_INVALID_REQUEST, 0);
        Ok(())
    }

    #[test]
    fn a_strategy_whose_model_cannot_predict_yet_is_explored_first() -> Result<()> {
        let mut maps = BRANCHING;
        maps[SubProcess::Shake.index()] = None;
        let core = branching_core(maps)?;
        for seed in 0..6 {
            let req = allowing(request(0, seed)?, &Strategy::ALL);
            let resp = core.answer(&req, false);
            assert_ne!(resp.flags & PLAN_RESP_EXPLORATORY, 0);
            assert_eq!(resp.strategy, STRATEGY_SHAKE, "seed {seed}");
            assert_eq!(resp.exploratory_stages, 0b10011);
            let b = &core.config.bounds;
            assert!(
                b.check(SubProcess::Shake, resp.actions[4].as_slice())
                    .is_ok()
            );
        }
        // Tipping alone is predictable: a tipping-only request is planned.
        let tip = core.answer(&allowing(request(0, 1)?, &[Strategy::Tip]), false);
        assert_eq!(tip.flags & PLAN_RESP_EXPLORATORY, 0);
        Ok(())
    }
}
