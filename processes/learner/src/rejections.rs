//! The journal of refused transitions, `<run-dir>/rejected.log`: one line per
//! transition the learner refused (`source  seq  episode  stage  reason`, tab-separated),
//! made durable before the ack that answers it. The ack covers a refused seq like a
//! stored one, so the sender drops it instead of re-sending it forever; after a restart
//! the journal tells the ack tracker which seqs were answered that way.
//!
//! A last line without its newline is a torn write (the crash came before the ack): it
//! is cut off with a warning. Any other malformed line is an error naming it, and the
//! file is left as it is.

use crate::transitions_log::LogError;
use std::path::Path;
use tasklevel_msgs::Header;
use tasklevel_process::journal::LineJournal;

/// File name of the journal inside the run directory.
pub const REJECTED_FILE: &str = "rejected.log";

/// One refused transition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    /// Sender id of its header.
    pub source: u32,
    /// The sender's sequence number of it.
    pub seq: u64,
    /// Episode it belongs to.
    pub episode: u64,
    /// Stage (sub-process) index it claims.
    pub stage: u32,
    /// Why it was refused (one line).
    pub reason: String,
}

impl Rejection {
    /// The refusal of the transition with header `h`.
    pub fn new(h: &Header, reason: &str) -> Self {
        Self {
            source: h.source,
            seq: h.seq,
            episode: h.episode,
            stage: h.stage,
            reason: reason.replace(['\t', '\n', '\r'], " "),
        }
    }

    /// The header fields that identify it.
    pub fn header(&self) -> Header {
        Header::new(self.source, self.seq, self.episode, self.stage, 0.0)
    }

    fn line(&self) -> String {
        format!(
            "{}\t{}\t{}\t{}\t{}",
            self.source, self.seq, self.episode, self.stage, self.reason
        )
    }

    fn parse(line: &str) -> Result<Self, String> {
        let fields: Vec<&str> = line.splitn(5, '\t').collect();
        let [source, seq, episode, stage, reason] = fields.as_slice() else {
            return Err(format!("{} tab-separated fields, want 5", fields.len()));
        };
        let num = |name: &str, v: &str| -> Result<u64, String> {
            v.parse::<u64>().map_err(|e| format!("{name} {v:?}: {e}"))
        };
        Ok(Self {
            source: u32::try_from(num("source", source)?).map_err(|e| format!("source: {e}"))?,
            seq: num("seq", seq)?,
            episode: num("episode", episode)?,
            stage: u32::try_from(num("stage", stage)?).map_err(|e| format!("stage: {e}"))?,
            reason: reason.to_string(),
        })
    }
}

/// The open journal (append only).
#[derive(Debug)]
pub struct RejectionJournal(LineJournal);

impl RejectionJournal {
    /// Opens (or creates) `<dir>/rejected.log` and reads every refusal recorded so far;
    /// the second value is the length of a torn last line that was cut off (0: none).
    pub fn open(dir: &Path) -> Result<(Self, Vec<Rejection>, usize), LogError> {
        let o = LineJournal::open(&dir.join(REJECTED_FILE), Rejection::parse)?;
        Ok((Self(o.journal), o.records, o.torn))
    }

    /// Appends one refusal (durable after [`sync`](Self::sync)).
    pub fn append(&mut self, r: &Rejection) -> Result<(), LogError> {
        Ok(self.0.append(&r.line())?)
    }

    /// Makes every appended refusal durable.
    pub fn sync(&mut self) -> Result<(), LogError> {
        Ok(self.0.sync()?)
    }

    /// Path of the journal.
    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs::OpenOptions;
    use std::io::Write;
    use std::path::PathBuf;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tl-rejections-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        d
    }

    #[test]
    fn refusals_read_back_and_a_torn_line_is_cut() {
        let d = dir("torn");
        let a = Rejection::new(
            &Header::new(1, 4, 2, 1, 0.5),
            "state has\t5 values,\nwant 6",
        );
        let b = Rejection::new(&Header::new(2, 9, 3, 0, 0.0), "action has 3 values");
        {
            let (mut j, old, torn) = RejectionJournal::open(&d).expect("opens");
            assert!(old.is_empty() && torn == 0);
            j.append(&a).expect("append");
            j.append(&b).expect("append");
            j.sync().expect("sync");
        }
        // A crash in the middle of a third line.
        let path = d.join(REJECTED_FILE);
        let mut f = OpenOptions::new().append(true).open(&path).expect("open");
        f.write_all(b"3\t1\t0").expect("write");
        drop(f);
        let (_, read, torn) = RejectionJournal::open(&d).expect("opens");
        assert_eq!(read, vec![a.clone(), b]);
        assert_eq!(a.reason, "state has 5 values, want 6", "one line");
        assert_eq!(torn, 5);
        assert!(std::fs::read(&path).expect("read").ends_with(b"values\n"));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_malformed_line_is_an_error_naming_it_and_the_file_stays() {
        let d = dir("bad");
        let path = d.join(REJECTED_FILE);
        let text = "1\t0\t0\t1\tok\n1\tx\t0\t1\tbad seq\n";
        std::fs::write(&path, text).expect("write");
        let err = RejectionJournal::open(&d).expect_err("bad line");
        let msg = err.to_string();
        assert!(msg.contains("line 2") && msg.contains("seq"), "{msg}");
        assert_eq!(std::fs::read_to_string(&path).expect("read"), text);
        let _ = std::fs::remove_dir_all(&d);
    }
}
