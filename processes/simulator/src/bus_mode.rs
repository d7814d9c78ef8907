//! The simulator on the bus: plan requests at decision stages, transitions sent
//! reliably (kept until the learner acks them), an episode summary at the end.
//!
//! Lock-step: each plan request carries how many transitions of each stage this
//! simulator has sent, so the planner answers with models trained on all of them; with
//! the seeds below a run is reproducible whatever the process timing.

use crate::SimConfig;
use crate::episode::{
    BoxError, EpisodeIo, EpisodeOptions, EpisodeSummary, Transition, run_episode_io,
};
use anyhow::{Context, Result, bail};
use std::time::Duration;
use tasklevel_bus::{Bus, PlanClient, Publisher, ReliableSender, WaitMode};
use tasklevel_msgs as msgs;
use tasklevel_msgs::{
    ACKS, ActionVec, EPISODES, FixedVec, Header, MAX_STAGES, PLAN_FLAG_LOCK_STEP,
    PLAN_RESP_INVALID_REQUEST, PLAN_RESP_TIMED_OUT, PlanRequest, PlanResponse, StateVec,
    TRANSITIONS,
};

/// Settings of bus mode beyond the simulation config.
#[derive(Debug, Clone)]
pub struct BusOptions {
    /// Sender id in message headers (several simulators can feed one learner).
    pub source: u32,
    /// Ask the planner for lock-step answers.
    pub lock_step: bool,
    /// Longest wait for one plan, and for the learner at start-up.
    pub plan_timeout: Duration,
    /// First episode index (a restarted simulator continues where the run was).
    pub start_episode: u64,
}

impl Default for BusOptions {
    fn default() -> Self {
        Self {
            source: 1,
            lock_step: true,
            plan_timeout: Duration::from_secs(180),
            start_episode: 0,
        }
    }
}

/// Seed of a plan request: a mix of the run seed, the episode and the stage (so the
/// planner's random starts and exploration are reproducible).
pub fn request_seed(run_seed: u64, episode: u64, stage: usize) -> u32 {
    let mut z = run_seed ^ episode.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((stage as u64) << 56);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) as u32
}

/// The episode's plan bookkeeping.
#[derive(Debug, Default, Clone)]
struct EpisodePlans {
    exploratory: u8,
    predicted_return: Option<f64>,
    plan_time_us: u64,
    model_versions: [u64; MAX_STAGES],
}

/// Plans, transitions and summaries over the bus, as one [`EpisodeIo`].
pub struct BusEpisodeIo {
    bus: Bus,
    client: PlanClient,
    sender: ReliableSender<msgs::Transition>,
    episodes: Publisher<msgs::EpisodeSummary>,
    samples_sent: [u64; MAX_STAGES],
    seed: u64,
    target: f64,
    opts: BusOptions,
    plans: EpisodePlans,
}

impl std::fmt::Debug for BusEpisodeIo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BusEpisodeIo")
            .field("samples_sent", &self.samples_sent)
            .field("sender", &self.sender)
            .finish()
    }
}

impl BusEpisodeIo {
    /// Joins the bus, resumes numbering from the learner's ack, and waits for the learner
    /// (the ready handshake) so the first transition is not lost.
    pub fn connect(bus: Bus, cfg: &SimConfig, opts: BusOptions) -> Result<Self> {
        let mut sender = ReliableSender::create(&bus, TRANSITIONS, ACKS, opts.source)?;
        let episodes = bus.lossless_publisher(EPISODES, opts.source)?;
        let client = bus.plan_client(opts.source)?;
        let next = sender.resume(&bus, Duration::from_secs(2))?;
        tracing::info!(next_seq = next, "waiting for the learner");
        sender
            .wait_for_receiver(&bus, opts.plan_timeout)
            .context("no learner on the bus")?;
        Ok(Self {
            bus,
            client,
            sender,
            episodes,
            samples_sent: [0; MAX_STAGES],
            seed: cfg.seed,
            target: cfg.target,
            opts,
            plans: EpisodePlans::default(),
        })
    }

    /// Waits until the learner has acknowledged every transition sent.
    pub fn flush(&mut self, timeout: Duration) -> Result<()> {
        self.sender
            .wait_all_acked(&self.bus, timeout)
            .context("waiting for the learner's acks")
    }

    fn request(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<PlanResponse> {
        let req = PlanRequest {
            header: Header::new(self.opts.source, 0, episode, stage as u32, 0.0),
            state: StateVec::from_slice(state).context("state longer than the message allows")?,
            num_stages: tasklevel_task::NUM_SUBPROCESSES as u32,
            flags: if self.opts.lock_step {
                PLAN_FLAG_LOCK_STEP
            } else {
                0
            },
            samples_sent: self.samples_sent,
            reward_params: FixedVec::from_slice(&[self.target]).context("reward params")?,
            deadline_ms: self.opts.plan_timeout.as_millis().min(u32::MAX as u128) as u32,
            seed: request_seed(self.seed, episode, stage),
            ..Default::default()
        };
        let resp = self
            .client
            .request(&self.bus, req, self.opts.plan_timeout, WaitMode::Blocking)
            .with_context(|| format!("plan for episode {episode} stage {stage}"))?;
        if resp.flags & PLAN_RESP_INVALID_REQUEST != 0 {
            bail!(
                "the planner refused the request of episode {episode} stage {stage} (see its log)"
            );
        }
        if resp.flags & PLAN_RESP_TIMED_OUT != 0 {
            tracing::warn!(
                episode,
                stage,
                "planner answered after its lock-step timeout"
            );
        }
        Ok(resp)
    }
}

impl EpisodeIo for BusEpisodeIo {
    fn actions(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<Vec<f64>, BoxError> {
        let resp = self.request(episode, stage, state)?;
        let a = resp
            .actions
            .get(stage)
            .map(|a: &ActionVec| a.as_slice().to_vec())
            .unwrap_or_default();
        if a.is_empty() {
            return Err(
                format!("the plan for episode {episode} has no action for stage {stage}").into(),
            );
        }
        self.plans.exploratory |= resp.exploratory_stages & (1 << stage);
        self.plans.plan_time_us += resp.stats.plan_time_us;
        if self.plans.predicted_return.is_none() {
            self.plans.predicted_return = Some(resp.expected_return);
            self.plans.model_versions = resp.model_versions;
        }
        Ok(a)
    }

    fn transition(&mut self, t: &Transition) -> Result<(), BoxError> {
        let msg = msgs::Transition {
            header: Header::new(self.opts.source, 0, t.episode, t.stage as u32, t.sim_time),
            state: StateVec::from_slice(&t.x).ok_or("state too long")?,
            action: ActionVec::from_slice(&t.a).ok_or("action too long")?,
            next_state: StateVec::from_slice(&t.y).ok_or("next state too long")?,
        };
        self.sender.send(msg)?;
        if let Some(n) = self.samples_sent.get_mut(t.stage) {
            *n += 1;
        }
        Ok(())
    }

    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError> {
        let plans = std::mem::take(&mut self.plans);
        let mut actions = [ActionVec::default(); MAX_STAGES];
        for (slot, a) in actions.iter_mut().zip(&s.actions) {
            *slot = ActionVec::from_slice(a).ok_or("action too long")?;
        }
        let msg = msgs::EpisodeSummary {
            header: Header::new(self.opts.source, 0, s.episode, 0, s.duration),
            episode_return: s.ret,
            poured: s.poured,
            spilled: s.spilled,
            duration: s.duration,
            wall_time: s.wall_time,
            particles_conserved: u8::from(s.particles_conserved),
            exploratory_stages: plans.exploratory,
            actions,
            predicted_return: plans.predicted_return.unwrap_or(0.0),
            plan_time_us: plans.plan_time_us,
            model_versions: plans.model_versions,
            reward_params: FixedVec::from_slice(&[s.target]).ok_or("reward params")?,
            ..Default::default()
        };
        self.episodes.send(msg)?;
        Ok(())
    }
}

/// Runs the configured episodes on the bus, starting at `opts.start_episode`.
pub fn run_on_bus(cfg: &SimConfig, opts: BusOptions) -> Result<()> {
    let bus = Bus::from_env("simulator").context("joining the bus")?;
    let start = opts.start_episode;
    let mut io = BusEpisodeIo::connect(bus, cfg, opts)?;
    let mut k = start;
    while cfg.episodes == 0 || k < cfg.episodes {
        let opts = EpisodeOptions {
            index: k,
            record_dir: None,
        };
        // Same episode seeds as standalone mode.
        let s = run_episode_io(cfg, cfg.seed.wrapping_add(k), &opts, &mut io)
            .with_context(|| format!("episode {k}"))?;
        tracing::info!(
            episode = k,
            ret = format!("{:.4}", s.ret),
            poured = format!("{:.3}", s.poured),
            spilled = format!("{:.3}", s.spilled),
            wall = format!("{:.2}", s.wall_time),
            "episode"
        );
        k += 1;
    }
    io.flush(Duration::from_secs(60))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_seeds_differ_by_episode_and_stage() {
        let a = request_seed(1, 0, 0);
        assert_ne!(a, request_seed(1, 0, 1));
        assert_ne!(a, request_seed(1, 1, 0));
        assert_ne!(a, request_seed(2, 0, 0));
        assert_eq!(a, request_seed(1, 0, 0));
    }
}
