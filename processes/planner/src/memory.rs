//! The planner's memory of finished episodes, `<run-dir>/planner-episodes.jsonl`: one
//! JSON line per episode summary it took in (episode, return, actions by stage, its
//! first state and outcome). A
//! restarted planner reads it back, so it keeps its starting points and its exploration
//! rule, and a lock-step request that waits for the previous episode's summary (sent
//! once, before the restart) is not left waiting.
//!
//! A last line without its newline is a torn write and is dropped; any other malformed
//! line is an error naming it, and the file is left as it is.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tasklevel_process::journal::JsonJournal;
use tasklevel_task::{Reward, RewardWeights};

/// File name inside the run directory.
pub const MEMORY_FILE: &str = "planner-episodes.jsonl";

/// One remembered episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PastEpisode {
    /// The sender that ran it (the summary header's source; journals written before
    /// sources were kept apart hold only source 1's episodes).
    #[serde(default = "first_source")]
    pub source: u32,
    /// The episode index of that sender (from the summary's header).
    pub episode: u64,
    /// The summary's return, the reward of its final state (JSON field `return`;
    /// finite, or the journal is refused).
    #[serde(rename = "return")]
    pub episode_return: f64,
    /// Actions by sub-process id (`null` for one without action or off its branch).
    pub actions: Vec<Option<Vec<f64>>>,
    /// The flow-control strategy it ran (journals written before there were two hold
    /// tipping episodes only).
    #[serde(default)]
    pub strategy: tasklevel_task::Strategy,
    /// The outcome, so the episode can be scored again under other reward weights.
    pub outcome: Outcome,
    /// Its first state x0 (the context it was run in), to compare contexts by.
    pub initial_state: Vec<f64>,
    /// The return the models predicted for it on its branch at its first plan (absent
    /// for an exploratory or aborted episode, and in journals of before).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicted_return: Option<f64>,
}

fn first_source() -> u32 {
    1
}

/// What an episode poured and spilled, and the reward its return was computed with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Outcome {
    /// Fraction of the material in the receiver.
    pub poured: f64,
    /// Fraction of the material spilled.
    pub spilled: f64,
    /// The reward the return was computed with (the summary's reward parameters).
    pub reward: Reward,
}

impl Outcome {
    /// How well the episode did its own task (its own target) with misses weighed by
    /// `weights` (`own`: the return it was given, used as it is under its own weights).
    /// Its own target, not another one: the flow controller stops at the episode's
    /// target, so what it poured says how well it did that, not how it would do another.
    pub fn score(&self, own: f64, weights: RewardWeights) -> f64 {
        if weights == self.reward.weights {
            return own;
        }
        Reward {
            weights,
            ..self.reward
        }
        .of_amounts(self.poured, self.spilled)
        .unwrap_or(own)
    }
}

/// The journal, open for appending.
#[derive(Debug)]
pub struct EpisodeMemory(JsonJournal<PastEpisode>);

impl EpisodeMemory {
    /// Opens (or creates) the journal in `dir` and returns what it remembers, in order.
    pub fn open(dir: &Path) -> Result<(Self, Vec<PastEpisode>)> {
        let o = JsonJournal::<PastEpisode>::open(&dir.join(MEMORY_FILE))?;
        if o.torn > 0 {
            tracing::warn!(
                file = %o.journal.path().display(),
                bytes = o.torn,
                "dropped a torn last line (a crash mid-write)"
            );
        }
        if let Some((i, _)) = o
            .records
            .iter()
            .enumerate()
            .find(|(_, e)| !e.episode_return.is_finite())
        {
            bail!(
                "{}, line {}: return is not finite",
                o.journal.path().display(),
                i + 1
            );
        }
        Ok((Self(o.journal), o.records))
    }

    /// What the journal in `dir` remembers, without opening it for appending (the file
    /// is not changed).
    pub fn read(dir: &Path) -> Result<Vec<PastEpisode>> {
        Ok(JsonJournal::<PastEpisode>::read(&dir.join(MEMORY_FILE))?)
    }

    /// Appends one episode.
    pub fn append(&mut self, e: &PastEpisode) -> Result<()> {
        Ok(self.0.append(e)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs::OpenOptions;
    use std::io::Write;
    use std::path::PathBuf;

    fn dir(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("tl-planner-memory-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("dir");
        d
    }

    #[test]
    fn episodes_read_back_a_torn_line_is_dropped_and_a_bad_one_named() {
        let d = dir("rw");
        let a = PastEpisode {
            source: 1,
            episode: 0,
            episode_return: -0.25,
            actions: vec![Some(vec![0.3]), Some(vec![-0.01, 0.08]), None, None],
            strategy: tasklevel_task::Strategy::Tip,
            outcome: Outcome {
                poured: 0.45,
                spilled: 0.002,
                reward: Reward::new(0.5),
            },
            initial_state: vec![0.25, 0.01],
            predicted_return: Some(-0.5),
        };
        let b = PastEpisode {
            source: 1,
            episode: 1,
            episode_return: -12.5,
            ..a.clone()
        };
        {
            let (mut m, past) = EpisodeMemory::open(&d).expect("open");
            assert!(past.is_empty());
            m.append(&a).expect("append");
            m.append(&b).expect("append");
        }
        let path = d.join(MEMORY_FILE);
        let mut f = OpenOptions::new().append(true).open(&path).expect("open");
        f.write_all(b"{\"episode\": 2, \"ret").expect("write");
        drop(f);
        let (_, past) = EpisodeMemory::open(&d).expect("reopen");
        assert_eq!(past, vec![a, b]);
        std::fs::write(
            &path,
            "{\"episode\": 0, \"return\": -1, \"actions\": [], \"x\": 1}\n",
        )
        .expect("write");
        let err = format!("{:#}", EpisodeMemory::open(&d).expect_err("unknown field"));
        assert!(err.contains("line 1") && err.contains("x"), "{err}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
