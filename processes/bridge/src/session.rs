//! One robot connection as a state machine over lines: `hello`, then per episode
//! `observe` x0..x4 and `episode_end`. Every line is checked in full before anything is
//! sent on the bus, so a refused line changes nothing; every line gets exactly one reply.
//! Knows nothing of sockets ([`crate::server`] feeds it) and talks to the rest of the
//! system through an [`EpisodePeer`].

use anyhow::Result;
use std::time::Instant;
use tasklevel_episode::robot::{
    BridgeMessage, ErrorCode, ObservationKind, PROTOCOL_VERSION, RawFields, Refusal, RobotMessage,
    parse_robot_line,
};
use tasklevel_episode::{EpisodePeer, EpisodeRecord, EpisodeTask, Transition};
use tasklevel_task::{
    ActionBounds, FeatureSet, NUM_STATES, RawObservation, Reward, Strategy, SubProcess, features,
};

/// What the session needs to know of the run.
#[derive(Debug, Clone)]
pub struct RunSettings {
    /// The features the run's models learn on: what `features` observations must be
    /// and what raw observations are turned into.
    pub feature_set: FeatureSet,
    /// The action bounds sent in `welcome`; an executed action outside them is refused.
    pub bounds: ActionBounds,
    /// The reward: its target (sent in `welcome` and every `act` and `ack`, the robot's
    /// flow controller stops there) and weights.
    pub reward: Reward,
    /// Episodes in all (0 = forever).
    pub episodes: u64,
    /// The run's flow-control strategies; a robot pours by those its `hello` lists.
    pub strategies: Vec<Strategy>,
}

/// An episode between its x0 and its end.
#[derive(Debug)]
struct Episode {
    index: u64,
    /// The next boundary expected (1..=4), or [`NUM_STATES`] when only `episode_end` is.
    next_stage: usize,
    states: Vec<Vec<f64>>,
    /// The action sent for the last decision stage, until the robot reports what it ran.
    sent: Option<Vec<f64>>,
    /// Executed actions by sub-process id.
    actions: Vec<Vec<f64>>,
    /// The flow-control strategy (tipping until a stage-2 plan chose another).
    strategy: Strategy,
    raw: RawObservation,
    provided: Vec<&'static str>,
    started: Instant,
    last_time: f64,
}

/// Where the connection is.
#[derive(Debug)]
enum Phase {
    AwaitHello,
    Between,
    InEpisode(Box<Episode>),
}

/// The state of one robot connection.
#[derive(Debug)]
pub struct Session {
    run: RunSettings,
    kind: ObservationKind,
    phase: Phase,
    next_episode: u64,
    robot: String,
    /// The run's strategies the robot said it can carry out.
    strategies: Vec<Strategy>,
}

/// What a handled line did besides its reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Nothing the server needs to act on.
    None,
    /// An episode ended; the run needs no more episodes.
    RunComplete,
}

impl Session {
    /// A session that expects `hello` and then episode `next_episode`.
    pub fn new(run: RunSettings, next_episode: u64) -> Self {
        Self {
            run,
            kind: ObservationKind::Raw,
            phase: Phase::AwaitHello,
            next_episode,
            robot: String::new(),
            strategies: vec![Strategy::Tip],
        }
    }

    /// The next episode index the run expects.
    pub fn next_episode(&self) -> u64 {
        self.next_episode
    }

    /// The robot's name from its `hello` (empty before).
    pub fn robot(&self) -> &str {
        &self.robot
    }

    /// Whether an episode is in progress.
    pub fn in_episode(&self) -> bool {
        matches!(self.phase, Phase::InEpisode(_))
    }

    /// Handles one line: the reply to send, and what it did. Errors are the bus's
    /// (fatal for the bridge); refusals of the robot's line are replies.
    pub fn handle_line(
        &mut self,
        line: &str,
        peer: &mut dyn EpisodePeer,
    ) -> Result<(BridgeMessage, Progress)> {
        let msg = match parse_robot_line(line) {
            Ok(m) => m,
            Err(r) => return Ok((r.reply(), Progress::None)),
        };
        match self.handle(msg, peer)? {
            Ok(reply) => Ok(reply),
            Err(r) => {
                tracing::warn!(robot = %self.robot, refusal = %r, "refused a robot message");
                Ok((r.reply(), Progress::None))
            }
        }
    }

    /// The connection is gone: an episode in progress is sent as aborted (the
    /// transitions of its completed stages are already on their way) and the next
    /// connection starts at the next episode.
    pub fn disconnect(&mut self, peer: &mut dyn EpisodePeer) -> Result<()> {
        if let Phase::InEpisode(ep) = std::mem::replace(&mut self.phase, Phase::AwaitHello) {
            let (poured, spilled) = if ep.provided.contains(&"poured") {
                (ep.raw.poured, ep.raw.spilled)
            } else {
                (0.0, 0.0)
            };
            tracing::warn!(
                episode = ep.index,
                stages = ep.states.len() - 1,
                "robot gone mid-episode: the episode is recorded as aborted"
            );
            self.finish(peer, &ep, poured, spilled, ep.last_time, true)?;
        }
        Ok(())
    }

    /// The episode in progress, if any.
    fn episode(&self) -> Option<&Episode> {
        match &self.phase {
            Phase::InEpisode(ep) => Some(ep),
            _ => None,
        }
    }

    fn handle(
        &mut self,
        msg: RobotMessage,
        peer: &mut dyn EpisodePeer,
    ) -> Result<Result<(BridgeMessage, Progress), Refusal>> {
        match (msg, &mut self.phase) {
            (
                RobotMessage::Hello {
                    protocol,
                    robot,
                    observations,
                    strategies,
                },
                Phase::AwaitHello,
            ) => {
                if protocol != PROTOCOL_VERSION {
                    return Ok(Err(Refusal::field(
                        ErrorCode::Version,
                        "protocol",
                        format!("this bridge speaks protocol {PROTOCOL_VERSION}, not {protocol}"),
                    )));
                }
                let shared: Vec<Strategy> = self
                    .run
                    .strategies
                    .iter()
                    .copied()
                    .filter(|s| strategies.contains(s))
                    .collect();
                if shared.is_empty() {
                    let names = |v: &[Strategy]| v.iter().map(|s| s.name()).collect::<Vec<_>>();
                    return Ok(Err(Refusal::field(
                        ErrorCode::Strategy,
                        "strategies",
                        format!(
                            "the run pours by {:?}, this robot by {:?}: none in common",
                            names(&self.run.strategies),
                            names(&strategies)
                        ),
                    )));
                }
                tracing::info!(%robot, ?observations, strategies = ?shared, "robot connected");
                self.robot = robot;
                self.kind = observations;
                self.strategies = shared;
                self.phase = Phase::Between;
                let dims = self.run.feature_set.dims();
                let with_shake = self.strategies.contains(&Strategy::Shake);
                Ok(Ok((
                    BridgeMessage::Welcome {
                        protocol: PROTOCOL_VERSION,
                        episode: self.next_episode,
                        episodes: self.run.episodes,
                        feature_set: self.run.feature_set.name().to_string(),
                        state_dims: dims.to_vec(),
                        action_dims: SubProcess::ALL
                            .iter()
                            .filter(|&&s| s != SubProcess::Shake || with_shake)
                            .map(|&s| self.run.bounds.of(s).0.len())
                            .collect(),
                        bounds: self.run.bounds.clone(),
                        target: self.run.reward.target,
                        strategies: self.strategies.clone(),
                    },
                    Progress::None,
                )))
            }
            (RobotMessage::Hello { .. }, _) => Ok(Err(Refusal::line(
                ErrorCode::NotHello,
                "hello was already received on this connection",
            ))),
            (_, Phase::AwaitHello) => Ok(Err(Refusal::line(
                ErrorCode::NotHello,
                "the first message of a connection must be hello",
            ))),
            (
                RobotMessage::Observe {
                    episode,
                    stage,
                    time,
                    executed,
                    raw,
                    features,
                },
                _,
            ) => self.observe(peer, episode, stage, time, executed, raw, features),
            (
                RobotMessage::EpisodeEnd {
                    episode,
                    poured,
                    spilled,
                    time,
                },
                _,
            ) => self.episode_end(peer, episode, poured, spilled, time),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn observe(
        &mut self,
        peer: &mut dyn EpisodePeer,
        episode: u64,
        stage: usize,
        time: Option<f64>,
        executed: Option<Vec<f64>>,
        raw: Option<Box<RawFields>>,
        feature_vec: Option<Vec<f64>>,
    ) -> Result<Result<(BridgeMessage, Progress), Refusal>> {
        // Order: stage 0 of the next episode between episodes, else the next boundary.
        let (want_episode, want_stage) = match &self.phase {
            Phase::InEpisode(ep) => (ep.index, ep.next_stage),
            _ => (self.next_episode, 0),
        };
        if episode != want_episode || stage != want_stage {
            let what = if want_stage >= NUM_STATES {
                format!("episode_end of episode {want_episode}")
            } else {
                format!("observe of episode {want_episode} stage {want_stage}")
            };
            let field = if episode != want_episode {
                "episode"
            } else {
                "stage"
            };
            return Ok(Err(Refusal::field(
                ErrorCode::Order,
                field,
                format!("got observe of episode {episode} stage {stage}, expected {what}"),
            )));
        }
        if let Err(r) = check_time(time) {
            return Ok(Err(r));
        }
        // The action the robot ran in the stage that ended here.
        let action = if stage == 0 {
            if executed.is_some() {
                return Ok(Err(Refusal::field(
                    ErrorCode::Dims,
                    "executed",
                    "x0 ends no stage: there is no executed action to report",
                )));
            }
            None
        } else {
            let strategy = self.episode().map_or(Strategy::Tip, |ep| ep.strategy);
            let sub = strategy.chain()[stage - 1];
            let (lo, _) = self.run.bounds.of(sub);
            let sent = self.episode().and_then(|ep| ep.sent.clone());
            match (executed, lo.is_empty()) {
                (Some(a), true) if !a.is_empty() => {
                    return Ok(Err(Refusal::field(
                        ErrorCode::Dims,
                        "executed",
                        format!("{} has no action", sub.name()),
                    )));
                }
                (_, true) => Some(Vec::new()),
                (Some(a), false) => {
                    if let Err(r) = check_action(&self.run.bounds, sub, &a) {
                        return Ok(Err(r));
                    }
                    Some(a)
                }
                (None, false) => sent,
            }
        };
        let (mut obs, mut provided) = self
            .episode()
            .map(|ep| (ep.raw, ep.provided.clone()))
            .unwrap_or_default();
        let x = match self.state_of(stage, raw, feature_vec, &mut obs, &mut provided) {
            Ok(x) => x,
            Err(r) => return Ok(Err(r)),
        };
        // Everything checked: from here on the line is accepted.
        if stage == 0 {
            self.phase = Phase::InEpisode(Box::new(Episode {
                index: episode,
                next_stage: 0,
                states: Vec::new(),
                sent: None,
                actions: Vec::new(),
                strategy: Strategy::Tip,
                raw: obs,
                provided: Vec::new(),
                started: Instant::now(),
                last_time: 0.0,
            }));
        }
        let Phase::InEpisode(ep) = &mut self.phase else {
            unreachable!("an episode is in progress after its x0")
        };
        ep.raw = obs;
        ep.provided = provided;
        ep.last_time = time.unwrap_or_else(|| ep.started.elapsed().as_secs_f64());
        if let Some(a) = action {
            let sub = ep.strategy.chain()[stage - 1];
            let t = Transition {
                episode,
                stage: sub.index(),
                x: ep.states[stage - 1].clone(),
                a: a.clone(),
                y: x.clone(),
                sim_time: ep.last_time,
            };
            peer.transition(&t)?;
            if !a.is_empty() {
                // Kept by sub-process id: shaking's is 4.
                ep.actions.resize(sub.index(), Vec::new());
                ep.actions.push(a);
            }
        }
        ep.states.push(x.clone());
        ep.next_stage = stage + 1;
        ep.sent = None;
        // After the move the strategy is chosen, unless the robot only tips.
        let flow = stage == SubProcess::FlowControl.position();
        let decision = if flow {
            self.strategies != [Strategy::Tip]
        } else {
            stage < tasklevel_task::NUM_SUBPROCESSES
                && !self
                    .run
                    .bounds
                    .of(Strategy::Tip.chain()[stage])
                    .0
                    .is_empty()
        };
        let target = self.run.reward.target;
        if decision {
            let task = EpisodeTask {
                reward: self.run.reward,
                initial_state: ep.states[0].clone(),
                strategies: self.strategies.clone(),
            };
            let plan = peer.plan(episode, stage, &x, &task)?;
            ep.sent = Some(plan.action.clone());
            if flow {
                ep.strategy = plan.strategy;
            }
            return Ok(Ok((
                BridgeMessage::Act {
                    episode,
                    stage,
                    action: plan.action,
                    predicted_return: plan.predicted_return,
                    return_sd: plan.return_sd,
                    exploratory: plan.exploratory,
                    target,
                    strategy: flow.then_some(plan.strategy),
                },
                Progress::None,
            )));
        }
        Ok(Ok((
            BridgeMessage::Ack {
                episode,
                stage,
                target,
            },
            Progress::None,
        )))
    }

    /// x_stage from the observation, merging raw fields into the episode's observation.
    fn state_of(
        &self,
        stage: usize,
        raw: Option<Box<RawFields>>,
        feature_vec: Option<Vec<f64>>,
        obs: &mut RawObservation,
        provided: &mut Vec<&'static str>,
    ) -> Result<Vec<f64>, Refusal> {
        let set = self.run.feature_set;
        match (self.kind, raw, feature_vec) {
            (ObservationKind::Raw, Some(raw), None) => {
                for (name, v) in raw.numbers() {
                    if !v.is_finite() {
                        return Err(Refusal::field(
                            ErrorCode::NotFinite,
                            format!("raw.{name}"),
                            "not finite",
                        ));
                    }
                }
                for (name, v) in [
                    ("poured", raw.poured),
                    ("spilled", raw.spilled),
                    ("flow.left_source", raw.flow.map(|f| f.left_source)),
                ] {
                    if let Some(v) = v {
                        check_fraction(format!("raw.{name}"), v)?;
                    }
                }
                if stage == 0 {
                    *obs = RawObservation::default();
                    provided.clear();
                }
                raw.merge_into(obs, self.run.reward.target);
                for f in raw.present() {
                    if !provided.contains(&f) {
                        provided.push(f);
                    }
                }
                let needed = set
                    .raw_fields(stage)
                    .map_err(|e| Refusal::field(ErrorCode::Order, "stage", e.to_string()))?;
                if let Some(missing) = needed.iter().find(|f| !provided.contains(f)) {
                    return Err(Refusal::field(
                        ErrorCode::Missing,
                        format!("raw.{missing}"),
                        format!("x{stage} of the {} features needs it", set.name()),
                    ));
                }
                features(set, stage, obs)
                    .map_err(|e| Refusal::field(ErrorCode::NotFinite, "raw", e.to_string()))
            }
            (ObservationKind::Features, None, Some(x)) => {
                let want = set.dims()[stage];
                if x.len() != want {
                    return Err(Refusal::field(
                        ErrorCode::Dims,
                        "features",
                        format!("x{stage} has {want} values, got {}", x.len()),
                    ));
                }
                if x.iter().any(|v| !v.is_finite()) {
                    return Err(Refusal::field(
                        ErrorCode::NotFinite,
                        "features",
                        "not finite",
                    ));
                }
                if stage == NUM_STATES - 1 {
                    for (i, name) in ["features[0] (poured)", "features[1] (spill)"]
                        .iter()
                        .enumerate()
                    {
                        let scale = if i == 0 {
                            1.0
                        } else {
                            tasklevel_task::SPILL_SCALE
                        };
                        if !(0.0..=scale).contains(&x[i]) {
                            return Err(Refusal::field(
                                ErrorCode::OutOfRange,
                                *name,
                                format!("{} is outside [0, {scale}]", x[i]),
                            ));
                        }
                    }
                }
                Ok(x)
            }
            (kind, _, _) => {
                let (want, other) = match kind {
                    ObservationKind::Raw => ("raw", "features"),
                    ObservationKind::Features => ("features", "raw"),
                };
                Err(Refusal::field(
                    ErrorCode::Dims,
                    want,
                    format!(
                        "this robot said it sends {want} observations: give {want} and no {other}"
                    ),
                ))
            }
        }
    }

    fn episode_end(
        &mut self,
        peer: &mut dyn EpisodePeer,
        episode: u64,
        poured: f64,
        spilled: f64,
        time: Option<f64>,
    ) -> Result<Result<(BridgeMessage, Progress), Refusal>> {
        let ready = match &self.phase {
            Phase::InEpisode(ep) => ep.index == episode && ep.next_stage == NUM_STATES,
            _ => false,
        };
        if !ready {
            let expected = match &self.phase {
                Phase::InEpisode(ep) if ep.next_stage < NUM_STATES => {
                    format!("observe of episode {} stage {}", ep.index, ep.next_stage)
                }
                Phase::InEpisode(ep) => format!("episode_end of episode {}", ep.index),
                _ => format!("observe of episode {} stage 0", self.next_episode),
            };
            return Ok(Err(Refusal::field(
                ErrorCode::Order,
                "episode",
                format!("got episode_end of episode {episode}, expected {expected}"),
            )));
        }
        for (name, v) in [("poured", poured), ("spilled", spilled)] {
            if let Err(r) = check_fraction(name.to_string(), v) {
                return Ok(Err(r));
            }
        }
        if let Err(r) = check_time(time) {
            return Ok(Err(r));
        }
        let Phase::InEpisode(ep) = std::mem::replace(&mut self.phase, Phase::Between) else {
            unreachable!("checked above")
        };
        let duration = time.unwrap_or_else(|| ep.started.elapsed().as_secs_f64());
        let ret = self.finish(peer, &ep, poured, spilled, duration, false)?;
        let done = self.run.episodes > 0 && self.next_episode >= self.run.episodes;
        Ok(Ok((
            BridgeMessage::EpisodeDone { episode, ret },
            if done {
                Progress::RunComplete
            } else {
                Progress::None
            },
        )))
    }

    /// Sends the episode's record and moves on to the next episode; returns the return.
    fn finish(
        &mut self,
        peer: &mut dyn EpisodePeer,
        ep: &Episode,
        poured: f64,
        spilled: f64,
        duration: f64,
        aborted: bool,
    ) -> Result<f64> {
        let reward = self.run.reward;
        let ret = reward.of_amounts(poured, spilled)?;
        let actions = ep.actions.clone();
        peer.episode_end(&EpisodeRecord {
            episode: ep.index,
            ret,
            poured,
            spilled,
            target: reward.target,
            weights: reward.weights,
            initial_state: ep.states.first().cloned().unwrap_or_default(),
            duration,
            wall_time: ep.started.elapsed().as_secs_f64(),
            particles_conserved: true,
            actions,
            aborted,
            strategy: ep.strategy,
        })?;
        self.next_episode = ep.index + 1;
        Ok(ret)
    }
}

/// An optional time stamp: finite when given.
fn check_time(time: Option<f64>) -> Result<(), Refusal> {
    match time {
        Some(t) if !t.is_finite() => {
            Err(Refusal::field(ErrorCode::NotFinite, "time", "not finite"))
        }
        _ => Ok(()),
    }
}

/// An amount: a finite fraction in [0, 1].
fn check_fraction(field: String, v: f64) -> Result<(), Refusal> {
    if !v.is_finite() {
        return Err(Refusal::field(ErrorCode::NotFinite, field, "not finite"));
    }
    if !(0.0..=1.0).contains(&v) {
        return Err(Refusal::field(
            ErrorCode::OutOfRange,
            field,
            format!("{v} is not a fraction in [0, 1]"),
        ));
    }
    Ok(())
}

/// The executed action of `sub`: its length, finite, in the bounds.
fn check_action(bounds: &ActionBounds, sub: SubProcess, a: &[f64]) -> Result<(), Refusal> {
    use tasklevel_task::TaskError;
    bounds.check(sub, a).map_err(|e| match e {
        TaskError::Dim { .. } => Refusal::field(ErrorCode::Dims, "executed", e.to_string()),
        TaskError::OutOfBounds { .. } => {
            Refusal::field(ErrorCode::OutOfBounds, "executed", e.to_string())
        }
        _ => Refusal::field(ErrorCode::NotFinite, "executed", e.to_string()),
    })
}
