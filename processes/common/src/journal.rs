//! Line journals: append-only text files with one record per line (the learner's
//! refusals, the planner's episode memory, an episode sender's received plans).
//!
//! A last line without its newline is a torn write (a crash in the middle of an append):
//! [`LineJournal::open`] cuts it off and says how many bytes it cut. Any other malformed
//! line is an error naming the file and the line, and the file is left as it is.

use serde::Serialize;
use serde::de::DeserializeOwned;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

/// A file operation that failed: what was being done, to which file, and why.
#[derive(Debug, thiserror::Error)]
#[error("{op} {path}: {source}")]
pub struct FileError {
    /// What was being done (`"reading"`, `"locking"`, `"appending to"`).
    pub op: &'static str,
    /// The file.
    pub path: String,
    /// The I/O error.
    #[source]
    pub source: std::io::Error,
}

/// Maps an I/O error of `op` on `path` to a [`FileError`]: `.map_err(file_error("reading", path))`.
pub fn file_error(op: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> FileError {
    let path = path.display().to_string();
    move |source| FileError { op, path, source }
}

/// Errors of a line journal.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// A file operation failed.
    #[error(transparent)]
    Io(#[from] FileError),
    /// A complete line is malformed.
    #[error("{path}, line {line}: {why}. The file was left unchanged; inspect or move it aside")]
    BadLine {
        /// The journal's path.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        why: String,
    },
    /// A record could not be written as one line.
    #[error("{path}: cannot append a record: {why}")]
    Encode {
        /// The journal's path.
        path: String,
        /// What is wrong with it.
        why: String,
    },
}

/// Makes the appends to an append-only `file` durable (`fdatasync`) when `unsynced`
/// says some are not yet, and clears it: one system call per batch of appends.
pub fn sync_appends(file: &File, unsynced: &mut bool) -> std::io::Result<()> {
    if *unsynced {
        file.sync_data()?;
        *unsynced = false;
    }
    Ok(())
}

/// An append-only journal of text lines.
#[derive(Debug)]
pub struct LineJournal {
    path: PathBuf,
    file: File,
    unsynced: bool,
}

/// A journal as found when opened.
#[derive(Debug)]
pub struct Opened<T, J> {
    /// The journal, open for appending.
    pub journal: J,
    /// Every complete record, in file order.
    pub records: Vec<T>,
    /// Bytes of a torn last line that were cut off (0: none).
    pub torn: usize,
}

impl LineJournal {
    /// Opens (or creates) the journal at `path` and parses every complete line with
    /// `parse` (an `Err` names what is wrong with the line). A torn last line is cut off
    /// only after every complete line parsed.
    pub fn open<T>(
        path: &Path,
        parse: impl Fn(&str) -> Result<T, String>,
    ) -> Result<Opened<T, Self>, JournalError> {
        let file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(path)
            .map_err(file_error("opening", path))?;
        let (records, complete, torn) = read_lines(path, parse)?;
        if torn > 0 {
            file.set_len(complete as u64)
                .and_then(|_| file.sync_all())
                .map_err(file_error("truncating", path))?;
        }
        Ok(Opened {
            journal: Self {
                path: path.to_path_buf(),
                file,
                unsynced: false,
            },
            records,
            torn,
        })
    }

    /// Appends `line` (without its newline; durable after [`sync`](Self::sync)).
    pub fn append(&mut self, line: &str) -> Result<(), JournalError> {
        if line.contains(['\n', '\r']) {
            return Err(JournalError::Encode {
                path: self.path.display().to_string(),
                why: "the record holds a line break".into(),
            });
        }
        let mut bytes = Vec::with_capacity(line.len() + 1);
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
        self.file
            .write_all(&bytes)
            .map_err(file_error("appending to", &self.path))?;
        self.unsynced = true;
        Ok(())
    }

    /// Makes every appended line durable.
    pub fn sync(&mut self) -> Result<(), JournalError> {
        sync_appends(&self.file, &mut self.unsynced).map_err(file_error("syncing", &self.path))?;
        Ok(())
    }

    /// Path of the journal.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Every complete line of `path` parsed with `parse`, the length of the complete part
/// and the bytes of a torn last line after it (read only: the file is not changed).
fn read_lines<T>(
    path: &Path,
    parse: impl Fn(&str) -> Result<T, String>,
) -> Result<(Vec<T>, usize, usize), JournalError> {
    let bytes = std::fs::read(path).map_err(file_error("reading", path))?;
    let complete = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let bad = |line: usize, why: String| JournalError::BadLine {
        path: path.display().to_string(),
        line,
        why,
    };
    let text = std::str::from_utf8(&bytes[..complete]).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        bad(line, "not UTF-8".into())
    })?;
    let records = text
        .lines()
        .enumerate()
        .map(|(i, line)| parse(line).map_err(|why| bad(i + 1, why)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok((records, complete, bytes.len() - complete))
}

/// A line journal of JSON records of type `T` (unknown fields are the type's business:
/// use `#[serde(deny_unknown_fields)]`).
#[derive(Debug)]
pub struct JsonJournal<T> {
    lines: LineJournal,
    _records: PhantomData<fn(T)>,
}

impl<T: Serialize + DeserializeOwned> JsonJournal<T> {
    /// Opens (or creates) the journal at `path` and reads its records.
    pub fn open(path: &Path) -> Result<Opened<T, Self>, JournalError> {
        let o = LineJournal::open(path, |line| {
            serde_json::from_str::<T>(line).map_err(|e| e.to_string())
        })?;
        Ok(Opened {
            journal: Self {
                lines: o.journal,
                _records: PhantomData,
            },
            records: o.records,
            torn: o.torn,
        })
    }

    /// The complete records of the journal at `path`, without opening it for appending
    /// (the file is not changed; a torn last line is left out).
    pub fn read(path: &Path) -> Result<Vec<T>, JournalError> {
        read_lines(path, |line| {
            serde_json::from_str::<T>(line).map_err(|e| e.to_string())
        })
        .map(|(records, _, _)| records)
    }

    /// Appends one record (durable after [`sync`](Self::sync)).
    pub fn append(&mut self, record: &T) -> Result<(), JournalError> {
        let line = serde_json::to_string(record).map_err(|e| JournalError::Encode {
            path: self.lines.path.display().to_string(),
            why: e.to_string(),
        })?;
        self.lines.append(&line)
    }

    /// Makes every appended record durable.
    pub fn sync(&mut self) -> Result<(), JournalError> {
        self.lines.sync()
    }

    /// Path of the journal.
    pub fn path(&self) -> &Path {
        self.lines.path()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Rec {
        k: u64,
        v: Vec<f64>,
    }

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tl-journal-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        d
    }

    #[test]
    fn a_journal_cut_at_any_byte_keeps_every_complete_record() {
        let d = scratch("cut");
        let path = d.join("j.jsonl");
        let recs: Vec<Rec> = (0..4)
            .map(|k| Rec {
                k,
                v: vec![0.1 * k as f64, -1.5e-7],
            })
            .collect();
        {
            let mut j = JsonJournal::<Rec>::open(&path).expect("open").journal;
            for r in &recs {
                j.append(r).expect("append");
            }
            j.sync().expect("sync");
        }
        let full = std::fs::read(&path).expect("read");
        let ends: Vec<usize> = full
            .iter()
            .enumerate()
            .filter(|(_, b)| **b == b'\n')
            .map(|(i, _)| i + 1)
            .collect();
        for cut in 0..=full.len() {
            std::fs::write(&path, &full[..cut]).expect("write");
            let o = JsonJournal::<Rec>::open(&path).expect("a torn tail is not an error");
            let whole = ends.iter().filter(|&&e| e <= cut).count();
            assert_eq!(o.records, recs[..whole], "cut at {cut}");
            let kept = ends.get(whole.wrapping_sub(1)).copied().unwrap_or(0);
            assert_eq!(o.torn, cut - kept, "cut at {cut}");
            assert_eq!(std::fs::read(&path).expect("read"), full[..kept]);
            // Appending after the cut continues a well-formed journal.
            let mut j = o.journal;
            j.append(&recs[0]).expect("append");
            drop(j);
            let again = JsonJournal::<Rec>::open(&path).expect("reopen");
            assert_eq!(again.records.len(), whole + 1);
        }
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_malformed_line_is_named_and_the_file_left_as_it_is() {
        let d = scratch("bad");
        let path = d.join("j.jsonl");
        let text = "{\"k\":1,\"v\":[]}\n{\"k\":2,\"v\":[],\"x\":1}\n{\"k\":3";
        std::fs::write(&path, text).expect("write");
        let err = JsonJournal::<Rec>::open(&path).expect_err("unknown field");
        let msg = err.to_string();
        assert!(msg.contains("line 2") && msg.contains('x'), "{msg}");
        assert_eq!(std::fs::read_to_string(&path).expect("read"), text);
        std::fs::write(&path, b"{\"k\":1,\"v\":[]}\n\xff\xfe\n").expect("write");
        let msg = JsonJournal::<Rec>::open(&path)
            .expect_err("utf-8")
            .to_string();
        assert!(msg.contains("line 2") && msg.contains("UTF-8"), "{msg}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_record_with_a_line_break_is_refused() {
        let d = scratch("newline");
        let path = d.join("j.log");
        let mut j = LineJournal::open(&path, |l| Ok(l.to_string()))
            .expect("open")
            .journal;
        assert!(j.append("two\nlines").is_err());
        j.append("one line").expect("append");
        drop(j);
        let o = LineJournal::open(&path, |l| Ok(l.to_string())).expect("open");
        assert_eq!(o.records, vec!["one line".to_string()]);
        let _ = std::fs::remove_dir_all(&d);
    }
}
