//! The planner's memory of finished episodes, `<run-dir>/planner-episodes.jsonl`: one
//! JSON line per episode summary it took in (episode, return, actions by stage). A
//! restarted planner reads it back, so it keeps its starting points and its exploration
//! rule, and a lock-step request that waits for the previous episode's summary (sent
//! once, before the restart) is not left waiting.
//!
//! A last line without its newline is a torn write and is dropped; any other malformed
//! line is an error naming it, and the file is left as it is.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

/// File name inside the run directory.
pub const MEMORY_FILE: &str = "planner-episodes.jsonl";

/// One remembered episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PastEpisode {
    pub episode: u64,
    #[serde(rename = "return")]
    pub episode_return: f64,
    /// Actions by stage (`null` for a stage without action).
    pub actions: Vec<Option<Vec<f64>>>,
}

/// The journal, open for appending.
#[derive(Debug)]
pub struct EpisodeMemory {
    path: PathBuf,
    file: File,
}

impl EpisodeMemory {
    /// Opens (or creates) the journal in `dir` and returns what it remembers, in order.
    pub fn open(dir: &Path) -> Result<(Self, Vec<PastEpisode>)> {
        let path = dir.join(MEMORY_FILE);
        let file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let complete = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        let text = std::str::from_utf8(&bytes[..complete])
            .with_context(|| format!("{}: not UTF-8", path.display()))?;
        let mut past = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let e: PastEpisode = serde_json::from_str(line)
                .with_context(|| format!("{}, line {}", path.display(), i + 1))?;
            if !e.episode_return.is_finite() {
                bail!("{}, line {}: return is not finite", path.display(), i + 1);
            }
            past.push(e);
        }
        if complete < bytes.len() {
            tracing::warn!(file = %path.display(), "dropped a torn last line (a crash mid-write)");
            file.set_len(complete as u64)
                .with_context(|| format!("truncating {}", path.display()))?;
        }
        Ok((Self { path, file }, past))
    }

    /// Appends one episode.
    pub fn append(&mut self, e: &PastEpisode) -> Result<()> {
        let mut line = serde_json::to_string(e).context("encoding a past episode")?;
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .with_context(|| format!("appending to {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            episode: 0,
            episode_return: -0.25,
            actions: vec![Some(vec![0.3]), Some(vec![-0.01, 0.08]), None, None],
        };
        let b = PastEpisode {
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
