//! One episode on the bus, whoever runs it: plan requests at decision stages (with the
//! lock-step sample counts), transitions through the reliable sender (kept until the
//! learner acks them) and the episode summary at the end. The simulator (rapier physics)
//! and the hardware bridge (a robot over TCP) both drive their episodes through
//! [`BusEpisodeIo`], so on the bus the two cannot be told apart.
//!
//! An episode's summary goes out only once the learner has acknowledged all of the
//! episode's transitions, so a summary marks an episode whose data is durable.
//!
//! Lock-step: each plan request carries how many transitions of each stage this sender
//! has sent, so the planner answers with models trained on all of them; with the seeds
//! of [`request_seed`] a run is reproducible whatever the process timing.
//!
//! A restarted sender resumes from the learner's ack ([`Resume`]): its counts continue
//! from what the learner stored, and when it re-runs the interrupted episode it does not
//! send the stages the learner already has (they would be the same samples again). Every
//! plan it was answered and every summary it sent is kept in a journal in the run
//! directory ([`SENDER_JOURNAL`]): a re-run episode that reaches a decision stage in the
//! same state executes the same action as before the crash (although the planner's
//! models have since learned from the episode's first stages), so in lock-step mode the
//! re-run continues exactly as the undisturbed episode would have; and the last summary
//! is published again at start-up, so a planner that was down when it was first sent
//! still gets it (summaries are replayed to late joiners).

#![warn(missing_docs)]

pub mod robot;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tasklevel_bus::{Bus, PlanClient, Publisher, ReliableSender, WaitMode};
use tasklevel_msgs as msgs;
use tasklevel_msgs::{
    ACKS, ActionVec, EPISODES, FixedVec, Header, MAX_STAGES, PLAN_FLAG_LOCK_STEP,
    PLAN_RESP_INVALID_REQUEST, PLAN_RESP_TIMED_OUT, PlanRequest, SourceAck, StateVec, TRANSITIONS,
};
use tasklevel_process::journal::JsonJournal;

/// One transition of the chain, `(x_n, a_n) → x_{n+1}`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Transition {
    /// Episode index.
    pub episode: u64,
    /// Sub-process id (0–3 the tipping branch in order, 4 shaking; see
    /// `tasklevel_task::SubProcess`).
    pub stage: usize,
    /// x_n.
    pub x: Vec<f64>,
    /// a_n (empty for stages without an action).
    pub a: Vec<f64>,
    /// x_{n+1}.
    pub y: Vec<f64>,
    /// Time since the episode started at the end of the sub-process, s.
    pub sim_time: f64,
}

/// What the bus learns of a finished (or broken-off) episode. The simulator's
/// `EpisodeSummary` holds one (as `record`) beside what only it knows (seed, states,
/// particle counts, flow control's details); the bridge builds one from the robot's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRecord {
    /// Episode index.
    pub episode: u64,
    /// End reward R(x4) (of the measured amounts when aborted).
    pub ret: f64,
    /// Fraction of the material in the receiver.
    pub poured: f64,
    /// Fraction spilled.
    pub spilled: f64,
    /// Target amount of the reward.
    pub target: f64,
    /// Weights of the reward.
    pub weights: tasklevel_task::RewardWeights,
    /// The episode's first state x0 (its context).
    pub initial_state: Vec<f64>,
    /// Duration of the episode (simulated or robot time), s.
    pub duration: f64,
    /// Wall time, s.
    pub wall_time: f64,
    /// Particle accounting held (a robot reports true: it has no particles to lose).
    pub particles_conserved: bool,
    /// The executed actions per sub-process id (empty for sub-processes without one,
    /// not reached, or off the episode's branch).
    pub actions: Vec<Vec<f64>>,
    /// The episode was broken off before its end.
    pub aborted: bool,
    /// The flow-control strategy that ran (tipping in records from before there were
    /// two).
    #[serde(default)]
    pub strategy: tasklevel_task::Strategy,
}

impl EpisodeRecord {
    /// The reward the episode was scored with.
    pub fn reward(&self) -> tasklevel_task::Reward {
        tasklevel_task::Reward {
            target: self.target,
            weights: self.weights,
        }
    }
}

/// What the planner is told of the episode beside the state it plans from: how the
/// episode is scored, its first state (the context it runs in) and the flow-control
/// strategies whoever runs it can carry out.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeTask {
    /// The episode's reward.
    pub reward: tasklevel_task::Reward,
    /// Its first state x0.
    pub initial_state: Vec<f64>,
    /// The strategies the plans may choose among (the simulator's configured ones, or
    /// those of the run a robot's `hello` listed).
    pub strategies: Vec<tasklevel_task::Strategy>,
}

impl Default for EpisodeTask {
    fn default() -> Self {
        Self {
            reward: tasklevel_task::Reward::default(),
            initial_state: Vec::new(),
            strategies: vec![tasklevel_task::Strategy::Tip],
        }
    }
}

/// The planner's answer for one decision stage.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Action of the asked stage (at stage 2: of the chosen strategy's flow control,
    /// empty for tipping).
    pub action: Vec<f64>,
    /// The flow-control strategy of the plan.
    pub strategy: tasklevel_task::Strategy,
    /// Predicted expected return (0 for an exploratory answer).
    pub predicted_return: f64,
    /// Predicted spread of the return.
    pub return_sd: f64,
    /// The action is exploratory (random in bounds).
    pub exploratory: bool,
    /// The action is a past episode's, replayed instead of the optimised plan.
    pub replayed: bool,
}

/// What drives an episode needs from the rest of the system: [`BusEpisodeIo`] on the
/// bus, a recording double in tests.
pub trait EpisodePeer {
    /// The plan for decision stage `stage` (0 grasp, 1 move, 2 the strategy and its
    /// flow-control actions) of `episode` from the observed state, for the episode's
    /// task.
    fn plan(
        &mut self,
        episode: u64,
        stage: usize,
        state: &[f64],
        task: &EpisodeTask,
    ) -> Result<Plan>;
    /// Sends one transition.
    fn transition(&mut self, t: &Transition) -> Result<()>;
    /// Sends the episode's summary.
    fn episode_end(&mut self, r: &EpisodeRecord) -> Result<()>;
    /// Housekeeping while nothing else happens (acks, re-sends); false once the process
    /// was asked to stop (SIGTERM/SIGINT). Default: nothing to do, never stopped.
    fn idle(&mut self) -> Result<bool> {
        Ok(true)
    }
}

/// Settings of an episode sender on the bus.
#[derive(Debug, Clone)]
pub struct BusOptions {
    /// Sender id in message headers (several senders can feed one learner).
    pub source: u32,
    /// Ask the planner for lock-step answers.
    pub lock_step: bool,
    /// Longest wait for one plan, and for the learner at start-up.
    pub plan_timeout: Duration,
    /// First episode index (a restarted sender continues where the run was).
    pub start_episode: u64,
    /// Run seed (mixed into each plan request's seed).
    pub seed: u64,
    /// Journal of the plans answered and summaries sent (see [`sender_journal_path`]);
    /// `None`: not kept, a re-run episode asks the planner again.
    pub journal: Option<PathBuf>,
}

/// File name of a sender's journal in the run directory (`{source}`: its id).
pub const SENDER_JOURNAL: &str = "sender-source{source}.jsonl";

/// Path of the journal of sender `source` in `run_dir`.
pub fn sender_journal_path(run_dir: &Path, source: u32) -> PathBuf {
    run_dir.join(SENDER_JOURNAL.replace("{source}", &source.to_string()))
}

/// A line of the sender's journal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
enum Journaled {
    /// A plan request was answered.
    Plan(AnsweredPlan),
    /// An episode's summary was sent.
    Summary {
        record: EpisodeRecord,
        plans: EpisodePlans,
    },
}

/// One answered plan request, as journaled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AnsweredPlan {
    episode: u64,
    stage: usize,
    /// The state the request was made in: the answer is used again only in this state.
    state: Vec<f64>,
    action: Vec<f64>,
    expected_return: f64,
    return_sd: f64,
    exploratory_stages: u8,
    replayed: bool,
    planned_return: f64,
    plan_time_us: u64,
    model_versions: [u64; MAX_STAGES],
    /// The plan's strategy (tipping in journals from before there were two).
    #[serde(default)]
    strategy: tasklevel_task::Strategy,
    /// Per strategy, the plan's predicted return on its branch, when planned.
    #[serde(default)]
    branch_returns: [Option<f64>; msgs::NUM_STRATEGIES],
}

impl Default for BusOptions {
    fn default() -> Self {
        Self {
            source: 1,
            lock_step: true,
            plan_timeout: Duration::from_secs(180),
            start_episode: 0,
            seed: 1,
            journal: None,
        }
    }
}

/// The strategy of plan `resp` (one of `allowed`) and its action for decision stage
/// `stage`: at stage 2 the strategy's flow-control actions (none for tipping).
pub fn planned_action(
    resp: &msgs::PlanResponse,
    stage: usize,
    allowed: &[tasklevel_task::Strategy],
) -> Result<(tasklevel_task::Strategy, Vec<f64>)> {
    let strategy = tasklevel_task::Strategy::from_index(resp.strategy as usize)
        .filter(|s| allowed.contains(s))
        .with_context(|| {
            format!(
                "it pours by strategy {}, which is not allowed",
                resp.strategy
            )
        })?;
    let sub = strategy
        .chain()
        .get(stage)
        .copied()
        .with_context(|| format!("there is no stage {stage}"))?;
    let action = resp
        .actions
        .get(sub.index())
        .map(|a: &ActionVec| a.as_slice().to_vec())
        .unwrap_or_default();
    if action.is_empty() && sub != tasklevel_task::SubProcess::FlowControl {
        bail!("it has no action for stage {stage}");
    }
    Ok((strategy, action))
}

/// Seed of a plan request: a mix of the run seed, the episode and the stage (so the
/// planner's random starts and exploration are reproducible).
pub fn request_seed(run_seed: u64, episode: u64, stage: usize) -> u32 {
    let mut z = run_seed ^ episode.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((stage as u64) << 56);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) as u32
}

/// Where a restarted sender stands, from the learner's ack of its source.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Resume {
    /// Lock-step counts at the start of the first episode to run.
    pub samples_sent: [u64; MAX_STAGES],
    /// (episode, stage) up to which the learner has everything: transitions up to here
    /// are not sent again (only counted).
    pub stored_until: Option<(u64, u32)>,
}

impl Resume {
    /// The resume point for running episodes from `start_episode` on, given what the
    /// learner has of this source (`None`: nothing).
    pub fn from_ack(ack: Option<&SourceAck>, start_episode: u64) -> Self {
        let Some(a) = ack.filter(|a| a.stored > 0) else {
            return Self::default();
        };
        let mut samples_sent = a.stored_per_stage;
        let last = (a.last_episode, a.last_stage);
        if a.last_episode == start_episode {
            // The episode is run again from its start: its stored stages count only once
            // they are reached, as they did the first time.
            for n in samples_sent.iter_mut().take(a.last_stage as usize + 1) {
                *n = n.saturating_sub(1);
            }
        } else if a.last_episode > start_episode {
            tracing::warn!(
                start_episode,
                stored_until_episode = a.last_episode,
                "the learner has episodes past the start episode; lock-step counts may be off"
            );
        }
        Self {
            samples_sent,
            stored_until: (a.last_episode >= start_episode).then_some(last),
        }
    }

    /// Whether the learner has the transition of `episode`, `stage` already.
    pub fn is_stored(&self, episode: u64, stage: usize) -> bool {
        self.stored_until
            .is_some_and(|until| (episode, stage as u32) <= until)
    }
}

/// The episode's plan bookkeeping.
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct EpisodePlans {
    exploratory: u8,
    /// The first plan replayed a past episode's actions.
    replayed: bool,
    predicted_return: Option<f64>,
    /// The first plan's own prediction (differs from `predicted_return` when replayed).
    planned_return: Option<f64>,
    plan_time_us: u64,
    model_versions: [u64; MAX_STAGES],
    /// The first plan's predicted return per strategy's branch, when planned.
    #[serde(default)]
    branch_returns: [Option<f64>; msgs::NUM_STRATEGIES],
}

/// Plans, transitions and summaries over the bus.
pub struct BusEpisodeIo {
    bus: Bus,
    client: PlanClient,
    sender: ReliableSender<msgs::Transition>,
    episodes: Publisher<msgs::EpisodeSummary>,
    samples_sent: [u64; MAX_STAGES],
    resume: Resume,
    opts: BusOptions,
    plans: EpisodePlans,
    journal: Option<JsonJournal<Journaled>>,
    /// Answers of the journal for episodes from the start episode on.
    answered: BTreeMap<(u64, usize), AnsweredPlan>,
}

fn all_finite(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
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
    pub fn connect(bus: Bus, opts: BusOptions) -> Result<Self> {
        let mut sender = ReliableSender::create(&bus, TRANSITIONS, ACKS, opts.source)?;
        let episodes = bus.replaying_publisher(EPISODES, opts.source)?;
        let client = bus.plan_client(opts.source)?;
        let next = sender.resume(&bus, Duration::from_secs(2))?;
        let resume = Resume::from_ack(sender.resumed(), opts.start_episode);
        tracing::info!(
            next_seq = next,
            samples = ?&resume.samples_sent[..tasklevel_task::NUM_SUBPROCESSES],
            stored_until = ?resume.stored_until,
            "waiting for the learner"
        );
        sender
            .wait_for_receiver(&bus, opts.plan_timeout)
            .context("no learner on the bus")?;
        let (journal, answered, last_summary) = match &opts.journal {
            None => (None, BTreeMap::new(), None),
            Some(path) => {
                let o = JsonJournal::<Journaled>::open(path)?;
                if o.torn > 0 {
                    tracing::warn!(
                        file = %path.display(),
                        bytes = o.torn,
                        "cut a torn last line off the sender journal (a crash mid-write)"
                    );
                }
                let mut answered = BTreeMap::new();
                let mut last_summary = None;
                for entry in o.records {
                    match entry {
                        Journaled::Plan(p) if p.episode >= opts.start_episode => {
                            answered.insert((p.episode, p.stage), p);
                        }
                        Journaled::Summary { record, plans }
                            if record.episode < opts.start_episode =>
                        {
                            last_summary = Some((record, plans));
                        }
                        _ => {}
                    }
                }
                (Some(o.journal), answered, last_summary)
            }
        };
        let mut io = Self {
            bus,
            client,
            sender,
            episodes,
            samples_sent: resume.samples_sent,
            resume,
            opts,
            plans: EpisodePlans::default(),
            journal,
            answered,
        };
        if let Some((record, plans)) = last_summary {
            // For a planner that was down when it went out: summaries are replayed to late
            // joiners, and this new publisher has no history yet.
            tracing::info!(episode = record.episode, "last summary published again");
            io.send_summary(&record, plans)?;
        }
        Ok(io)
    }

    /// The answer journaled before a restart for this request, if it was made in the
    /// same state.
    fn answered_before(&self, episode: u64, stage: usize, state: &[f64]) -> Option<AnsweredPlan> {
        let p = self.answered.get(&(episode, stage))?;
        if p.state == state {
            tracing::info!(
                episode,
                stage,
                "re-run episode: the plan answered before the restart is executed again"
            );
            Some(p.clone())
        } else {
            tracing::warn!(
                episode,
                stage,
                "re-run episode reached the stage in another state than before the restart; \
                 asking the planner again"
            );
            None
        }
    }

    /// Makes `entry` durable (an entry with non-finite numbers, which JSON cannot
    /// hold, is left out with a warning).
    fn journal(&mut self, entry: &Journaled, finite: bool) -> Result<()> {
        let Some(j) = &mut self.journal else {
            return Ok(());
        };
        if finite {
            j.append(entry)?;
            j.sync()?;
        } else {
            tracing::warn!(?entry, "an entry with non-finite numbers is not journaled");
        }
        Ok(())
    }

    /// Makes the answer durable before it is acted on.
    fn journal_answer(&mut self, p: AnsweredPlan) -> Result<()> {
        let finite = all_finite(&p.state)
            && all_finite(&p.action)
            && all_finite(&[p.expected_return, p.return_sd, p.planned_return]);
        let entry = Journaled::Plan(p);
        self.journal(&entry, finite)?;
        if let Journaled::Plan(p) = entry {
            self.answered.insert((p.episode, p.stage), p);
        }
        Ok(())
    }

    /// Sends the summary of `r` with its plan bookkeeping.
    fn send_summary(&mut self, r: &EpisodeRecord, plans: EpisodePlans) -> Result<()> {
        let mut actions = [ActionVec::default(); MAX_STAGES];
        for (slot, a) in actions.iter_mut().zip(&r.actions) {
            *slot = ActionVec::from_slice(a).context("action too long")?;
        }
        let mut branch_returns = [0.0; msgs::NUM_STRATEGIES];
        let mut branches_planned = 0;
        for (s, r) in plans.branch_returns.iter().enumerate() {
            if let Some(r) = r {
                branch_returns[s] = *r;
                branches_planned |= 1 << s;
            }
        }
        let msg = msgs::EpisodeSummary {
            header: Header::new(self.opts.source, 0, r.episode, 0, r.duration),
            episode_return: r.ret,
            poured: r.poured,
            spilled: r.spilled,
            duration: r.duration,
            wall_time: r.wall_time,
            particles_conserved: u8::from(r.particles_conserved),
            exploratory_stages: plans.exploratory,
            aborted: u8::from(r.aborted),
            replayed: u8::from(plans.replayed),
            actions,
            predicted_return: plans.predicted_return.unwrap_or(0.0),
            planned_return: plans.planned_return.unwrap_or(0.0),
            initial_state: StateVec::from_slice(&r.initial_state)
                .context("initial state too long")?,
            plan_time_us: plans.plan_time_us,
            model_versions: plans.model_versions,
            reward_params: FixedVec::from_slice(&r.reward().params()).context("reward params")?,
            strategy: r.strategy.index() as u8,
            branches_planned,
            branch_returns,
            ..Default::default()
        };
        self.episodes.send(msg)?;
        Ok(())
    }

    /// The settings it was connected with.
    pub fn options(&self) -> &BusOptions {
        &self.opts
    }

    fn send_transition(&mut self, t: &Transition) -> Result<()> {
        let msg = msgs::Transition {
            header: Header::new(self.opts.source, 0, t.episode, t.stage as u32, t.sim_time),
            state: StateVec::from_slice(&t.x).context("state too long")?,
            action: ActionVec::from_slice(&t.a).context("action too long")?,
            next_state: StateVec::from_slice(&t.y).context("next state too long")?,
        };
        self.sender.send(msg)?;
        Ok(())
    }

    /// Asks the planner (blocking) for the action of `stage`.
    fn ask_planner(
        &mut self,
        episode: u64,
        stage: usize,
        state: &[f64],
        task: &EpisodeTask,
    ) -> Result<AnsweredPlan> {
        let (reward, initial_state) = (&task.reward, &task.initial_state);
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
            reward_params: FixedVec::from_slice(&reward.params()).context("reward params")?,
            deadline_ms: self.opts.plan_timeout.as_millis().min(u32::MAX as u128) as u32,
            seed: request_seed(self.opts.seed, episode, stage),
            initial_state: StateVec::from_slice(initial_state)
                .context("x0 longer than the message allows")?,
            strategies: tasklevel_task::Strategy::mask(&task.strategies),
            ..Default::default()
        };
        // While it waits, acks are taken and unacked transitions re-sent: a learner that
        // restarted meanwhile must get them, or a lock-step planner waits for it forever.
        let (sender, episodes) = (&mut self.sender, &self.episodes);
        let resp = self
            .client
            .request_while(
                &self.bus,
                req,
                self.opts.plan_timeout,
                WaitMode::Blocking,
                || {
                    sender.poll()?;
                    episodes.serve_joiners().map(drop)
                },
            )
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
        let (strategy, action) = planned_action(&resp, stage, &task.strategies)
            .with_context(|| format!("the plan for episode {episode} stage {stage}"))?;
        let mut branch_returns = [None; msgs::NUM_STRATEGIES];
        for (s, r) in branch_returns.iter_mut().enumerate() {
            if resp.branches_planned & (1 << s) != 0 {
                *r = Some(resp.branch_returns[s]);
            }
        }
        Ok(AnsweredPlan {
            episode,
            stage,
            state: state.to_vec(),
            action,
            expected_return: resp.expected_return,
            return_sd: resp.return_std,
            exploratory_stages: resp.exploratory_stages,
            replayed: resp.flags & msgs::PLAN_RESP_REPLAYED != 0,
            planned_return: resp.planned_return,
            plan_time_us: resp.stats.plan_time_us,
            model_versions: resp.model_versions,
            strategy,
            branch_returns,
        })
    }

    /// Waits until the learner has acknowledged every transition sent.
    pub fn flush(&mut self, timeout: Duration) -> Result<()> {
        self.sender
            .wait_all_acked(&self.bus, timeout)
            .context("waiting for the learner's acks")
    }
}

impl EpisodePeer for BusEpisodeIo {
    fn plan(
        &mut self,
        episode: u64,
        stage: usize,
        state: &[f64],
        task: &EpisodeTask,
    ) -> Result<Plan> {
        let answer = match self.answered_before(episode, stage, state) {
            Some(p) => p,
            None => {
                let p = self.ask_planner(episode, stage, state, task)?;
                self.journal_answer(p.clone())?;
                p
            }
        };
        let sub = answer
            .strategy
            .chain()
            .get(stage)
            .map_or(stage, |s| s.index());
        let exploratory = answer.exploratory_stages & (1 << sub);
        self.plans.exploratory |= exploratory;
        self.plans.plan_time_us += answer.plan_time_us;
        if self.plans.predicted_return.is_none() {
            self.plans.predicted_return = Some(answer.expected_return);
            self.plans.planned_return = Some(answer.planned_return);
            self.plans.replayed = answer.replayed;
            self.plans.model_versions = answer.model_versions;
            self.plans.branch_returns = answer.branch_returns;
        }
        Ok(Plan {
            action: answer.action,
            strategy: answer.strategy,
            predicted_return: answer.expected_return,
            return_sd: answer.return_sd,
            exploratory: exploratory != 0,
            replayed: answer.replayed,
        })
    }

    fn transition(&mut self, t: &Transition) -> Result<()> {
        if self.resume.is_stored(t.episode, t.stage) {
            tracing::info!(
                episode = t.episode,
                stage = t.stage,
                "the learner has this stage of the re-run episode already: not sent again"
            );
        } else {
            self.send_transition(t)?;
        }
        if let Some(n) = self.samples_sent.get_mut(t.stage) {
            *n += 1;
        }
        Ok(())
    }

    fn idle(&mut self) -> Result<bool> {
        self.sender.poll()?;
        self.episodes.serve_joiners()?;
        Ok(self.bus.sleep(Duration::ZERO).is_ok())
    }

    fn episode_end(&mut self, r: &EpisodeRecord) -> Result<()> {
        // The summary says the episode is done: only once the learner holds every one of
        // its transitions. Unacked transitions live in this process's memory only; a
        // sender that died after the summary would be restarted at the next episode and
        // they would be lost. Before the summary, a restart re-runs the episode instead.
        self.sender
            .wait_all_acked(&self.bus, self.opts.plan_timeout)
            .with_context(|| {
                format!(
                    "waiting for the learner to store episode {} before its summary",
                    r.episode
                )
            })?;
        let plans = std::mem::take(&mut self.plans);
        let finite = all_finite(&[
            r.ret,
            r.poured,
            r.spilled,
            r.target,
            r.duration,
            r.wall_time,
        ]) && all_finite(&r.reward().params())
            && all_finite(&r.initial_state)
            && r.actions.iter().all(|a| all_finite(a))
            && all_finite(
                &plans
                    .predicted_return
                    .into_iter()
                    .chain(plans.planned_return)
                    .collect::<Vec<_>>(),
            );
        let entry = Journaled::Summary {
            record: r.clone(),
            plans: plans.clone(),
        };
        self.journal(&entry, finite)?;
        self.send_summary(r, plans)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ack(per_stage: [u64; 4], last: (u64, u32)) -> SourceAck {
        let mut a = SourceAck {
            used: 1,
            stored: per_stage.iter().sum(),
            last_episode: last.0,
            last_stage: last.1,
            ..SourceAck::default()
        };
        a.stored_per_stage[..4].copy_from_slice(&per_stage);
        a
    }

    #[test]
    fn a_restarted_sender_counts_as_the_undisturbed_one_and_skips_what_is_stored() {
        // Nothing stored: a fresh start.
        assert_eq!(Resume::from_ack(None, 0), Resume::default());
        // Episodes 0..2 complete, episode 3 stored up to stage 1, and the sender re-runs
        // episode 3: at its start the undisturbed sender had sent 3 of every stage.
        let r = Resume::from_ack(Some(&ack([4, 4, 3, 3], (3, 1))), 3);
        assert_eq!(&r.samples_sent[..4], &[3, 3, 3, 3]);
        assert!(r.is_stored(3, 0) && r.is_stored(3, 1) && r.is_stored(2, 3));
        assert!(!r.is_stored(3, 2) && !r.is_stored(4, 0));
        // The last summary arrived, so the run goes on with episode 4: no re-run.
        let r = Resume::from_ack(Some(&ack([4, 4, 4, 4], (3, 3))), 4);
        assert_eq!(
            (&r.samples_sent[..4], r.stored_until),
            (&[4, 4, 4, 4][..], None)
        );
        // Episode 3 complete but its summary lost: all four stages are re-run unsent.
        let r = Resume::from_ack(Some(&ack([4, 4, 4, 4], (3, 3))), 3);
        assert_eq!(&r.samples_sent[..4], &[3, 3, 3, 3]);
        assert!((0..4).all(|n| r.is_stored(3, n)));
    }

    #[test]
    fn request_seeds_differ_by_episode_and_stage() {
        let a = request_seed(1, 0, 0);
        assert_ne!(a, request_seed(1, 0, 1));
        assert_ne!(a, request_seed(1, 1, 0));
        assert_ne!(a, request_seed(2, 0, 0));
        assert_eq!(a, request_seed(1, 0, 0));
    }
}
