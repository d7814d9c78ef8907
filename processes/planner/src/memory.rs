//! The planner's memory of finished episodes, `<run-dir>/planner-episodes.jsonl`: one
//! JSON line per episode summary it took in (episode, return, actions by stage). A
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
    /// Actions by stage (`null` for a stage without action).
    pub actions: Vec<Option<Vec<f64>>>,
    /// The outcome, so the episode can be scored again under another target; absent in
    /// journals written before it was kept.
    #[serde(default)]
    pub outcome: Option<Outcome>,
}

fn first_source() -> u32 {
    1
}

/// What an episode poured and spilled, and the target its return was computed for.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Outcome {
    /// Fraction of the material in the receiver.
    pub poured: f64,
    /// Fraction of the material spilled.
    pub spilled: f64,
    /// The target poured fraction the return was computed for (the summary's first
    /// reward parameter).
    pub target: f64,
}

impl Outcome {
    /// The return of this outcome under `target` (`own`: the return it was given, used
    /// as it is under its own target).
    pub fn score(&self, own: f64, target: f64) -> f64 {
        if target == self.target {
            return own;
        }
        tasklevel_task::reward_from_amounts(self.poured, self.spilled, target).unwrap_or(own)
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
            outcome: Some(Outcome {
                poured: 0.45,
                spilled: 0.002,
                target: 0.5,
            }),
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
