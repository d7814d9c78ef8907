//! What the planner knows (the latest model of every stage, past episodes) and how it
//! answers a plan request: exploratory random actions until every remaining stage is
//! predictable, stochastic DDP over the chain of learned models after that.

use crate::config::{Exploration, PlanMethod, PlannerConfig, Uncertainty};
use crate::memory::{Outcome, PastEpisode};
use anyhow::{Context, Result, bail};
use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::sync::Arc;
use tasklevel_ddp::{
    Actions, Bounds, Cem, Chain, CovPropagation, DdpConfig, DdpPlanner, EvalConfig, Evaluator,
    GridSearch, QuadraticReward, RandomSearch, Refinement, Search,
};
use tasklevel_models::{AnyModel, StochasticModel};
use tasklevel_msgs::{
    ActionVec, EpisodeSummary, MAX_STAGES, ModelUpdate, PLAN_FLAG_EXPLORE, PLAN_FLAG_LOCK_STEP,
    PLAN_RESP_EXPLORATORY, PLAN_RESP_INVALID_REQUEST, PLAN_RESP_TIMED_OUT, PlanRequest,
    PlanResponse, PlannerStats,
};
use tasklevel_process::ProcessConfig;
use tasklevel_task::{ChainSpec, TARGET_WEIGHT};

/// A stage's current model.
#[derive(Clone)]
pub struct StageModel {
    /// Samples it was trained on.
    pub version: u64,
    /// The decoded model, its dimensions checked against the stage's.
    pub model: Arc<dyn StochasticModel>,
}

impl std::fmt::Debug for StageModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StageModel")
            .field("version", &self.version)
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
    /// The return it was given (under its own target).
    ret: f64,
    /// To score it under another target.
    outcome: Option<Outcome>,
    actions: Actions,
}

impl Past {
    /// Its return under `target`: the reward is a function of the outcome, so a run that
    /// changes its target still ranks its past episodes by what it asks for now.
    fn score(&self, target: f64) -> f64 {
        self.outcome.map_or(self.ret, |o| o.score(self.ret, target))
    }
}

/// The pouring task's end reward as the planner's quadratic:
/// `R(x4) = −100 (target − x4[0])² − x4[1]²` (`x4[1]` is the scaled spill).
pub fn end_reward(target: f64) -> Result<QuadraticReward> {
    QuadraticReward::target(vec![target, 0.0], vec![TARGET_WEIGHT, 1.0])
        .map_err(|e| anyhow::anyhow!("end reward: {e}"))
}

impl PlannerCore {
    /// A planner without models or past episodes; errors when `config` does not
    /// validate.
    pub fn new(config: PlannerConfig) -> Result<Self> {
        config.validate()?;
        let spec = tasklevel_task::chain_spec(config.feature_set, &config.bounds);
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
        let (want_in, want_out) = (stage.input_dim + stage.action_dim, stage.output_dim);
        if header.input_dim as usize != want_in || header.output_dim as usize != want_out {
            bail!(
                "model update for stage {n} has dims {}→{}, the task needs {want_in}→{want_out}",
                header.input_dim,
                header.output_dim
            );
        }
        if header.version <= self.version(n) {
            return Ok(false);
        }
        let mut decoded = AnyModel::from_bytes(bytes)
            .with_context(|| format!("decoding stage {n} model version {}", header.version))?;
        decoded.set_prediction_precision(self.config.precision);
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
        self.models[n] = Some(StageModel {
            version: header.version,
            model,
        });
        Ok(true)
    }

    /// Remembers a finished episode's return and actions (starting points later), and
    /// returns it as the memory journal stores it.
    pub fn accept_episode(&mut self, s: &EpisodeSummary) -> PastEpisode {
        let e = PastEpisode {
            source: s.header.source,
            episode: s.header.episode,
            episode_return: s.episode_return,
            outcome: s.reward_params.as_slice().first().map(|&target| Outcome {
                poured: s.poured,
                spilled: s.spilled,
                target,
            }),
            actions: (0..self.spec.stages.len())
                .map(|n| s.actions.get(n).map(|a| a.as_slice().to_vec()))
                .collect(),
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
            },
        );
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
        let models_ready = (n..self.spec.stages.len().min(MAX_STAGES))
            .all(|k| self.version(k) >= req.samples_sent[k]);
        let e = req.header.episode;
        models_ready && (e == 0 || self.remembers(req.header.source, e - 1))
    }

    /// Whether `req` is answered in lock-step.
    pub fn lock_step(&self, req: &PlanRequest) -> bool {
        self.config.lock_step || req.flags & PLAN_FLAG_LOCK_STEP != 0
    }

    fn check_request(&self, req: &PlanRequest) -> Result<()> {
        let n = req.header.stage as usize;
        if req.num_stages as usize != self.spec.stages.len() {
            bail!(
                "request says {} stages, the task has {}",
                req.num_stages,
                self.spec.stages.len()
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
        Ok(())
    }

    fn target(req: &PlanRequest) -> f64 {
        req.reward_params
            .as_slice()
            .first()
            .copied()
            .unwrap_or(tasklevel_task::DEFAULT_TARGET)
    }

    /// Is every stage from `n` on predictable (enough samples, trained)?
    pub fn predictable_from(&self, n: usize) -> bool {
        (n..self.spec.stages.len()).all(|k| {
            self.models[k]
                .as_ref()
                .is_some_and(|m| m.version >= self.config.min_samples && m.model.is_predictable())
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

    fn chain(&self, target: f64) -> Result<Chain> {
        let mut b = Chain::builder(self.spec.state_dims.clone());
        for n in 0..self.spec.stages.len() {
            if let Some(m) = &self.models[n] {
                b = b.model(n, m.model.clone());
            }
            if let Some(bounds) = self.bounds(n)? {
                b = b.action(n, bounds);
                if let Some(&sub) = tasklevel_task::SubProcess::ALL.get(n) {
                    b = b.action_noise(n, self.config.action_noise.of(sub));
                }
            }
        }
        b = b.reward(self.spec.reward_stage, Arc::new(end_reward(target)?));
        b.build()
            .map_err(|e| anyhow::anyhow!("building the chain: {e}"))
    }

    /// The best past episode's actions (highest observed return) with the models' J,
    /// expected return and spread for them from `state` at stage `n`; `None` without a
    /// past episode that has actions for every stage from `n` on.
    #[allow(clippy::type_complexity)]
    fn incumbent(
        &self,
        chain: &Chain,
        n: usize,
        state: &[f64],
        eval: EvalConfig,
        target: f64,
    ) -> Result<Option<(Actions, f64, f64, f64)>> {
        let Some(Past { actions, .. }) = self
            .past
            .values()
            .filter(|p| {
                (n..self.spec.stages.len()).all(|k| {
                    self.spec.stages[k].action_dim == 0
                        || p.actions.get(k).is_some_and(Option::is_some)
                })
            })
            .max_by(|a, b| a.score(target).total_cmp(&b.score(target)))
        else {
            return Ok(None);
        };
        let ev = Evaluator::new(chain, n, state, eval).map_err(|e| anyhow::anyhow!("{e}"))?;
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

    /// The best past episodes' actions (by return under `target`), as starting points.
    fn warm_starts(&self, target: f64) -> Vec<Actions> {
        let mut v: Vec<(f64, &Past)> = self.past.values().map(|p| (p.score(target), p)).collect();
        v.sort_by(|a, b| b.0.total_cmp(&a.0));
        v.into_iter()
            .take(self.config.past_starts)
            .map(|(_, p)| p.actions.clone())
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
        let explore = req.flags & PLAN_FLAG_EXPLORE != 0
            || !self.predictable_from(n)
            || self.no_success_yet(req.header.episode, Self::target(req));
        let result = if explore {
            self.explore(req, &mut resp)
        } else {
            self.optimise(req, &mut resp)
        };
        if let Err(e) = result {
            // Numerical failure of planning: fall back to exploration, say so.
            tracing::warn!(episode = req.header.episode, stage = n, error = %e, "planning failed; exploring");
            resp.flags &= !PLAN_RESP_EXPLORATORY;
            if let Err(e) = self.explore(req, &mut resp) {
                tracing::warn!(error = %e, "exploration failed too");
                resp.flags |= PLAN_RESP_INVALID_REQUEST;
            }
        }
        resp
    }

    /// With `explore_until_return` set: is episode `episode` still within the
    /// exploration budget with no past episode at or above the threshold?
    pub fn no_success_yet(&self, episode: u64, target: f64) -> bool {
        let Some(threshold) = self.config.explore_until_return else {
            return false;
        };
        episode < self.config.max_exploration_episodes
            && self.past.values().all(|p| p.score(target) < threshold)
    }

    /// Uniform actions in bounds for the stages from `n` on, as absolute-stage slots.
    fn uniform_actions(&self, n: usize, rng: &mut StdRng) -> Vec<Option<Vec<f64>>> {
        (0..self.spec.stages.len())
            .map(|k| {
                let s = &self.spec.stages[k];
                (k >= n && s.action_dim > 0).then(|| {
                    s.action_lower
                        .iter()
                        .zip(&s.action_upper)
                        .map(|(&l, &h)| l + (h - l) * rng.random::<f64>())
                        .collect()
                })
            })
            .collect()
    }

    /// Smallest bound-normalised distance of `cand` (stages from `n` on) to the
    /// actions of any past episode; infinite without past episodes.
    fn distance_to_past(&self, n: usize, cand: &[Option<Vec<f64>>]) -> f64 {
        let mut best = f64::INFINITY;
        for Past { actions: past, .. } in self.past.values() {
            let mut d2 = 0.0;
            for (k, a) in cand.iter().enumerate().skip(n) {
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

    fn explore(&self, req: &PlanRequest, resp: &mut PlanResponse) -> Result<()> {
        const CANDIDATES: usize = 256;
        let n = req.header.stage as usize;
        let mut rng = StdRng::seed_from_u64(req.seed as u64 ^ 0x9e37_79b9_7f4a_7c15);
        let mut actions = self.uniform_actions(n, &mut rng);
        if self.config.exploration == Exploration::SpaceFilling && !self.past.is_empty() {
            let mut best = self.distance_to_past(n, &actions);
            for _ in 1..CANDIDATES {
                let cand = self.uniform_actions(n, &mut rng);
                let d = self.distance_to_past(n, &cand);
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
        resp.flags |= PLAN_RESP_EXPLORATORY;
        resp.expected_return = 0.0;
        resp.return_std = 0.0;
        Ok(())
    }

    fn optimise(&self, req: &PlanRequest, resp: &mut PlanResponse) -> Result<()> {
        let n = req.header.stage as usize;
        let chain = self.chain(Self::target(req))?;
        let config = DdpConfig {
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
        };
        let eval = config.eval;
        let warm = self.warm_starts(Self::target(req));
        let state = req.state.as_slice();
        let budget = self.config.search_budget;
        let plan = match self.config.method {
            PlanMethod::Ddp => DdpPlanner::new(config).plan(&chain, n, state, &warm),
            PlanMethod::Grid => {
                let params: usize = self.spec.stages[n..].iter().map(|s| s.action_dim).sum();
                let per_dim = (budget as f64)
                    .powf(1.0 / params.max(1) as f64)
                    .floor()
                    .max(1.0) as usize;
                GridSearch::new(per_dim).plan(&chain, n, state, eval, &[])
            }
            PlanMethod::Random => RandomSearch {
                samples: budget,
                seed: req.seed as u64,
                ..RandomSearch::default()
            }
            .plan(&chain, n, state, eval, &warm),
            PlanMethod::Cem => {
                let cem = Cem::default();
                Cem {
                    iterations: budget.div_ceil(cem.population),
                    seed: req.seed as u64,
                    ..cem
                }
                .plan(&chain, n, state, eval, &warm)
            }
        }
        .map_err(|e| anyhow::anyhow!("{:?}: {e}", self.config.method))?;
        let mut answer: (Actions, f64, f64) = (
            (0..self.spec.stages.len())
                .map(|k| plan.action(k).cloned())
                .collect(),
            plan.expected_return,
            plan.spread,
        );
        if let Some(z) = self.config.keep_best_within_sd.filter(|z| *z > 0.0)
            && let Some(best) =
                self.incumbent(&chain, n, req.state.as_slice(), eval, Self::target(req))?
            && plan.value - best.1 <= z * plan.spread
        {
            tracing::debug!(
                episode = req.header.episode,
                stage = n,
                planned = plan.value,
                incumbent = best.1,
                "keeping the best past actions: the models cannot tell them from the plan"
            );
            answer = (best.0, best.2, best.3);
        }
        for k in n..self.spec.stages.len() {
            if let Some(a) = answer.0.get(k).and_then(Option::as_ref) {
                resp.actions[k] = ActionVec::from_slice(a.as_slice()).context("action too long")?;
            }
        }
        resp.expected_return = answer.1;
        resp.return_std = answer.2;
        resp.stats = PlannerStats {
            starts: plan.stats.starts as u32,
            iterations: plan.stats.iterations as u32,
            evaluations: plan.stats.evaluations as u64,
            plan_time_us: plan.stats.wall_time.as_micros() as u64,
            wait_time_us: 0,
        };
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tasklevel_ddp::Reward;
    use tasklevel_msgs::Header;
    use tasklevel_task::ActionBounds;

    #[test]
    fn the_planner_reward_is_the_task_reward() -> Result<()> {
        let r = end_reward(0.3)?;
        for x in [[0.3, 0.0], [0.1, 0.5], [0.9, -0.2]] {
            let want = tasklevel_task::reward(&x, 0.3)?;
            let got = r.value(&x);
            assert!((want - got).abs() < 1e-12, "{x:?}: {want} vs {got}");
        }
        Ok(())
    }

    #[test]
    fn a_planner_restored_from_its_memory_decides_as_before() -> Result<()> {
        let config = PlannerConfig {
            explore_until_return: Some(-5.0),
            ..PlannerConfig::default()
        };
        let mut first = PlannerCore::new(config.clone())?;
        let mut summary = EpisodeSummary {
            header: Header::new(1, 0, 0, 0, 0.0),
            episode_return: -0.5,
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
        assert!(!first.no_success_yet(1, 0.5) && !restored.no_success_yet(1, 0.5));
        assert!(fresh.no_success_yet(1, 0.5));
        assert_eq!(restored.warm_starts(0.5), first.warm_starts(0.5));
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
        let chain = PlannerCore::new(config)?.chain(0.5)?;
        let sd = |n: usize| chain.action_noise(n).map(|v| v.as_slice().to_vec());
        assert_eq!(sd(0), Some(vec![0.02]));
        assert_eq!(sd(1), Some(vec![0.01, 0.0]));
        assert_eq!((sd(2), sd(3)), (None, None));
        let exact = PlannerCore::new(PlannerConfig::default())?.chain(0.5)?;
        assert!((0..4).all(|n| exact.action_noise(n).is_none()));
        Ok(())
    }

    #[test]
    fn a_stage_without_model_gets_an_exploratory_answer_in_bounds() -> Result<()> {
        let core = PlannerCore::new(PlannerConfig::default())?;
        let req = PlanRequest {
            header: Header::new(0, 0, 0, 0, 0.0),
            state: tasklevel_msgs::StateVec::from_slice(&[0.1, 0.2]).context("fits")?,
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
    /// pour_x 0.1: x1 = (x0, a0); x2 = (0, 0, a1, a0); x3 = (0.3 + 2·lip_x,
    /// 0.5 − 0.5·grasp, 0, 0); x4 = (x3[0], x3[1]): poured 0.3 + 2·pour_x, spill
    /// 0.5 − 0.5·grasp.
    fn feed_linear_chain(core: &mut PlannerCore) -> Result<()> {
        type StageMap = fn(&[f64]) -> Vec<f64>;
        let maps: [StageMap; 4] = [
            |x| x.to_vec(),
            |x| vec![0.0, 0.0, x[3], x[4], x[2]],
            |x| vec![0.3 + 2.0 * x[2], 0.5 - 0.5 * x[4], 0.0, 0.0],
            |x| vec![x[0], x[1]],
        ];
        let mut rng = StdRng::seed_from_u64(11);
        for (n, map) in maps.iter().enumerate() {
            let s = &core.spec.stages[n];
            let (din, dout) = (s.input_dim + s.action_dim, s.output_dim);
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
        Ok(())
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
        };
        let config = PlannerConfig {
            bounds: narrow.clone(),
            ..PlannerConfig::default()
        };
        let req = |seed: u32| PlanRequest {
            header: Header::new(0, 0, 0, 0, 0.0),
            state: tasklevel_msgs::StateVec::from_slice(&[0.3, 0.1]).unwrap_or_default(),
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
            let state: &[f64] = if stage == 0 {
                &[0.3, 0.1]
            } else {
                &[0.3, 0.1, 0.5]
            };
            req.state = tasklevel_msgs::StateVec::from_slice(state).context("fits")?;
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
        let (din, dout) = (
            core.spec.stages[0].input_dim + core.spec.stages[0].action_dim,
            core.spec.stages[0].output_dim,
        );
        let mut other =
            tasklevel_models::Lwr::new(din, dout, tasklevel_models::LwrConfig::default())?;
        let mut rng = StdRng::seed_from_u64(5);
        for _ in 0..31 {
            let x: Vec<f64> = (0..din).map(|_| rng.random_range(0.0..2.0)).collect();
            let y: Vec<f64> = x.iter().map(|v| 0.5 * v - 0.1).collect();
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
        let s = &f64_core.spec.stages[0];
        let (din, dout) = (s.input_dim + s.action_dim, s.output_dim);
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
            header: Header::new(0, 0, 0, 0, 0.0),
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
            let m = core.models[0].as_ref().context("stage 0 model")?;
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
        let mut s = EpisodeSummary {
            header: Header::new(0, 0, episode, 0, 0.0),
            episode_return: ret,
            ..Default::default()
        };
        s.actions[0] = ActionVec::from_slice(&[a0]).context("a0")?;
        s.actions[1] = ActionVec::from_slice(&a1).context("a1")?;
        Ok(s)
    }

    fn request(episode: u64, seed: u32) -> Result<PlanRequest> {
        Ok(PlanRequest {
            header: Header::new(0, 0, episode, 0, 0.0),
            state: tasklevel_msgs::StateVec::from_slice(&[0.3, 0.1]).context("fits")?,
            num_stages: 4,
            seed,
            ..Default::default()
        })
    }

    #[test]
    fn past_episodes_are_ranked_by_their_outcome_under_the_asked_target() -> Result<()> {
        let mut core = PlannerCore::new(PlannerConfig {
            past_starts: 1,
            explore_until_return: Some(-1.0),
            ..PlannerConfig::default()
        })?;
        // Episode 0 poured 0.5 (return 0 for target 0.5), episode 1 poured 0.3 (-4).
        for (e, ret, poured, a0) in [(0, 0.0, 0.5, 0.2), (1, -4.0, 0.3, 0.9)] {
            let mut s = past_episode(e, ret, a0, [0.0, 0.08])?;
            s.poured = poured;
            s.reward_params = tasklevel_msgs::FixedVec::from_slice(&[0.5]).context("target")?;
            core.accept_episode(&s);
        }
        let first_grasp = |target: f64| -> Option<f64> {
            core.warm_starts(target)
                .first()
                .and_then(|a| a[0].as_ref())
                .map(|a| a[0])
        };
        assert_eq!(first_grasp(0.5), Some(0.2));
        // Asked for 0.3, the episode that poured 0.3 is the best one (return 0, not -4).
        assert_eq!(first_grasp(0.3), Some(0.9));
        // The exploration rule too: under 0.7 neither is within 1 of the best return.
        assert!(!core.no_success_yet(2, 0.5) && !core.no_success_yet(2, 0.3));
        assert!(core.no_success_yet(2, 0.7));
        Ok(())
    }

    #[test]
    fn the_best_past_actions_are_kept_when_the_models_cannot_tell_them_from_the_plan() -> Result<()>
    {
        // The linear chain's optimum is grasp 1, pour_x 0.1 (return 0.5 + spill 0): a past
        // episode at grasp 0.9, pour_x 0.09 is predicted slightly worse.
        let answer_with = |margin: Option<f64>| -> Result<PlanResponse> {
            let mut core = PlannerCore::new(PlannerConfig {
                keep_best_within_sd: margin,
                ..PlannerConfig::default()
            })?;
            feed_linear_chain(&mut core)?;
            core.accept_episode(&past_episode(0, -3.0, 0.2, [-0.1, 0.05])?);
            core.accept_episode(&past_episode(1, -0.1, 0.9, [0.09, 0.08])?);
            Ok(core.answer(&request(2, 1)?, false))
        };
        let a = |r: &PlanResponse| (r.actions[0].as_slice()[0], r.actions[1].as_slice()[0]);
        let planned = answer_with(None)?;
        assert_eq!(planned.flags & PLAN_RESP_EXPLORATORY, 0);
        let (g, x) = a(&planned);
        // (pour_x within the LWR fits' bias of the linear maps.)
        assert!(
            g > 0.99 && (x - 0.1).abs() < 0.002,
            "the optimum: grasp {g}, pour_x {x}"
        );
        // A wide margin keeps the best past episode's actions (not the worse one's) ...
        let kept = answer_with(Some(1e6))?;
        assert_eq!(a(&kept), (0.9, 0.09));
        assert!(kept.expected_return < planned.expected_return);
        // ... and a margin below the predicted gain does not; 0 is off.
        assert_eq!(a(&answer_with(Some(1e-9))?), (g, x));
        assert_eq!(a(&answer_with(Some(0.0))?), (g, x));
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
                filling.distance_to_past(0, &cand)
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
            explore_until_return: Some(-5.0),
            max_exploration_episodes: 8,
            ..PlannerConfig::default()
        };
        let mut core = PlannerCore::new(config)?;
        feed_linear_chain(&mut core)?;
        for e in 0..4 {
            core.accept_episode(&past_episode(e, -25.0, 0.5, [0.1, 0.08])?);
        }
        let resp = core.answer(&request(4, 1)?, false);
        assert_ne!(resp.flags & PLAN_RESP_EXPLORATORY, 0, "all failed: explore");
        // The budget is bounded.
        assert_eq!(
            core.answer(&request(8, 1)?, false).flags & PLAN_RESP_EXPLORATORY,
            0
        );
        core.accept_episode(&past_episode(4, -0.5, 0.5, [0.0, 0.08])?);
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
}
