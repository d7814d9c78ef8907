//! The episode's interface to the outside: where actions come from ([`ActionSource`]),
//! where transitions and the summary go ([`TransitionSink`]), both in one object
//! ([`EpisodeIo`]), and an in-memory sink ([`CollectSink`]).

use super::{EpisodeSummary, Transition};
use tasklevel_task::{RawObservation, Reward, Strategy};

/// Boxed error from an action source or sink implementation (e.g. a bus error).
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Chooses the actions of a decision stage.
pub trait ActionSource {
    /// Episode `episode` starts, scored with `reward` (its target is the one the flow
    /// controller stops at). Default: nothing to do.
    fn begin(&mut self, episode: u64, reward: &Reward) -> Result<(), BoxError> {
        let _ = (episode, reward);
        Ok(())
    }

    /// Actions for sub-process `stage` (its id: 0 = grasp, 1 = move, 4 = shaking's
    /// amplitude and frequency) of `episode`, given the observed state it starts from
    /// `state` (x0, x1 or x2). Must return the sub-process's action dimension; values are
    /// clamped into the bounds.
    fn actions(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<Vec<f64>, BoxError>;

    /// The flow-control strategy of `episode`, asked after the move with the observed
    /// `x2` (before shaking's actions are). Default: tipping.
    fn strategy(&mut self, episode: u64, x2: &[f64]) -> Result<Strategy, BoxError> {
        let _ = (episode, x2);
        Ok(Strategy::Tip)
    }
}

/// Receives what an episode produces.
pub trait TransitionSink {
    /// One transition `(x_n, a_n) → x_{n+1}`, sent right after sub-process `n` ends.
    fn transition(&mut self, t: &Transition) -> Result<(), BoxError>;
    /// The episode summary, sent at the end of the episode.
    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError>;
}

/// An action source and a transition sink in one object, e.g. a bus client that owns
/// all its ports (which are not `Send`) and counts the transitions it has sent for
/// its plan requests. Anything implementing both traits is one.
pub trait EpisodeIo {
    /// See [`ActionSource::begin`].
    fn begin(&mut self, episode: u64, reward: &Reward) -> Result<(), BoxError> {
        let _ = (episode, reward);
        Ok(())
    }
    /// See [`ActionSource::actions`].
    fn actions(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<Vec<f64>, BoxError>;
    /// See [`ActionSource::strategy`].
    fn strategy(&mut self, episode: u64, x2: &[f64]) -> Result<Strategy, BoxError> {
        let _ = (episode, x2);
        Ok(Strategy::Tip)
    }
    /// See [`TransitionSink::transition`].
    fn transition(&mut self, t: &Transition) -> Result<(), BoxError>;
    /// See [`TransitionSink::episode_end`].
    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError>;
    /// The raw observation at boundary `stage` (x_stage), before the transition that
    /// ends there and the action request that starts from it (e.g. for a client that
    /// plays a robot and sends raw observations). Default: nothing.
    fn observed(
        &mut self,
        episode: u64,
        stage: usize,
        raw: &RawObservation,
        time: f64,
    ) -> Result<(), BoxError> {
        let _ = (episode, stage, raw, time);
        Ok(())
    }
}

impl<T: ActionSource + TransitionSink> EpisodeIo for T {
    fn begin(&mut self, episode: u64, reward: &Reward) -> Result<(), BoxError> {
        ActionSource::begin(self, episode, reward)
    }
    fn actions(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<Vec<f64>, BoxError> {
        ActionSource::actions(self, episode, stage, state)
    }
    fn strategy(&mut self, episode: u64, x2: &[f64]) -> Result<Strategy, BoxError> {
        ActionSource::strategy(self, episode, x2)
    }
    fn transition(&mut self, t: &Transition) -> Result<(), BoxError> {
        TransitionSink::transition(self, t)
    }
    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError> {
        TransitionSink::episode_end(self, s)
    }
}

/// A separate source and sink seen as one [`EpisodeIo`].
pub(super) struct Split<'a> {
    pub(super) source: &'a mut dyn ActionSource,
    pub(super) sink: &'a mut dyn TransitionSink,
}

impl EpisodeIo for Split<'_> {
    fn begin(&mut self, episode: u64, reward: &Reward) -> Result<(), BoxError> {
        self.source.begin(episode, reward)
    }
    fn actions(&mut self, episode: u64, stage: usize, state: &[f64]) -> Result<Vec<f64>, BoxError> {
        self.source.actions(episode, stage, state)
    }
    fn strategy(&mut self, episode: u64, x2: &[f64]) -> Result<Strategy, BoxError> {
        self.source.strategy(episode, x2)
    }
    fn transition(&mut self, t: &Transition) -> Result<(), BoxError> {
        self.sink.transition(t)
    }
    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError> {
        self.sink.episode_end(s)
    }
}

/// Keeps everything in memory (tests, tools).
#[derive(Debug, Default)]
pub struct CollectSink {
    /// Transitions received.
    pub transitions: Vec<Transition>,
    /// Summaries received.
    pub summaries: Vec<EpisodeSummary>,
}

impl TransitionSink for CollectSink {
    fn transition(&mut self, t: &Transition) -> Result<(), BoxError> {
        self.transitions.push(t.clone());
        Ok(())
    }
    fn episode_end(&mut self, s: &EpisodeSummary) -> Result<(), BoxError> {
        self.summaries.push(s.clone());
        Ok(())
    }
}
