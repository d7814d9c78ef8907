//! The durable transition log `<run-dir>/transitions.log`.
//!
//! Layout: a 16-byte header — magic `TLTRANS\0`, format version (u32 LE), reserved u32
//! (zero) — then records `[u32 len][u32 crc32 of body][body]` (little endian), the body
//! being the bincode-2 (serde, standard config) encoding of a [`LogRecord`]. A record is
//! appended with one `write` and made durable with `sync_data` before any ack covers it.
//!
//! Loading is strict in the middle and forgiving at the end: a torn last record (a
//! crash mid-write: too short, or complete in length but with a bad checksum, or a run of
//! zero bytes) is cut off with a warning and its bytes are kept in
//! `transitions.log.tail-<n>`; any bad record followed by more data is corruption, and
//! the load stops with an error naming its index and byte offset, leaving the file as it
//! is.

use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use tasklevel_msgs::{Header, Transition};
use tasklevel_process::journal::{FileError, file_error};

/// File name of the log inside the run directory.
pub const LOG_FILE: &str = "transitions.log";
/// First bytes of the file.
pub const MAGIC: [u8; 8] = *b"TLTRANS\0";
/// Version of the record layout; bump on any change of [`LogRecord`] or of what its
/// states mean. 2: the pouring task's states carry the episode's context.
pub const FORMAT_VERSION: u32 = 2;
/// Length of the file header.
pub const HEADER_LEN: usize = 16;
/// Length of a record's frame (length + checksum).
pub const FRAME_LEN: usize = 8;
/// Largest body accepted. A body of the largest contract vectors is ~850 bytes; a bigger
/// length field can only come from damage.
pub const MAX_BODY_LEN: usize = 4096;

/// One stored transition: (x_n, a_n) → x_{n+1} with where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogRecord {
    /// Sender id (`header.source`).
    pub source: u32,
    /// Sender's sequence number.
    pub seq: u64,
    /// Episode index.
    pub episode: u64,
    /// Stage n of the sub-process.
    pub stage: u32,
    /// Simulated (or robot) time at the transition.
    pub sim_time: f64,
    /// x_n.
    pub state: Vec<f64>,
    /// a_n (empty for a stage without action).
    pub action: Vec<f64>,
    /// x_{n+1}.
    pub next_state: Vec<f64>,
}

impl LogRecord {
    /// What the stage's model learns of this transition: the learned components of
    /// x_{n+1} (the carried ones are copies of x_n).
    pub fn target(&self, spec: &tasklevel_task::StageSpec) -> Vec<f64> {
        spec.learned_part(&self.next_state)
    }

    /// The record of a received transition.
    pub fn from_transition(t: &Transition) -> Self {
        Self {
            source: t.header.source,
            seq: t.header.seq,
            episode: t.header.episode,
            stage: t.header.stage,
            sim_time: t.header.sim_time,
            state: t.state.as_slice().to_vec(),
            action: t.action.as_slice().to_vec(),
            next_state: t.next_state.as_slice().to_vec(),
        }
    }

    /// The header fields the ack tracker needs.
    pub fn header(&self) -> Header {
        Header::new(
            self.source,
            self.seq,
            self.episode,
            self.stage,
            self.sim_time,
        )
    }

    /// The model input [x_n; a_n].
    pub fn input(&self) -> Vec<f64> {
        let mut v = Vec::with_capacity(self.state.len() + self.action.len());
        v.extend_from_slice(&self.state);
        v.extend_from_slice(&self.action);
        v
    }

    /// Frame and body as written to the file.
    pub fn encode(&self) -> Result<Vec<u8>, LogError> {
        let body = bincode::serde::encode_to_vec(self, bincode::config::standard())
            .map_err(|e| LogError::Encode(e.to_string()))?;
        if body.len() > MAX_BODY_LEN {
            return Err(LogError::Encode(format!(
                "record of {} bytes exceeds {MAX_BODY_LEN}",
                body.len()
            )));
        }
        let mut out = Vec::with_capacity(FRAME_LEN + body.len());
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        out.extend_from_slice(&body);
        Ok(out)
    }
}

/// Errors of the transition log.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// A file operation failed.
    #[error(transparent)]
    Io(#[from] FileError),
    /// The file does not start with a valid header.
    #[error("{path} is not a transition log of this version: {why}")]
    BadHeader {
        /// The log file.
        path: String,
        /// What is wrong with the header (too short, magic, version).
        why: String,
    },
    /// A record in the middle of the file is damaged.
    #[error(
        "{path}: record {index} at byte offset {offset} is corrupt ({why}); {index} good \
         record(s) precede it and more data follows, so this is not a torn write. The file \
         was left unchanged; inspect it, or move it aside (or cut it at offset {offset}) \
         to start"
    )]
    Corrupt {
        /// The log file.
        path: String,
        /// 0-based index of the damaged record (= the number of good ones before it).
        index: u64,
        /// Byte offset of the damaged record in the file.
        offset: u64,
        /// What is wrong with it (length, checksum, decoding).
        why: String,
    },
    /// Another process holds the log.
    #[error("{path} is locked by another learner (one learner per run directory)")]
    Locked {
        /// The log file.
        path: String,
    },
    /// A text journal beside the log (the refusals) is unreadable or malformed.
    #[error(transparent)]
    Journal(#[from] tasklevel_process::journal::JournalError),
    /// A record could not be encoded.
    #[error("cannot encode a log record: {0}")]
    Encode(String),
}

/// A torn tail found at the end of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tail {
    /// Byte offset where the good prefix ends.
    pub offset: u64,
    /// Number of bytes after it.
    pub len: u64,
    /// Why the bytes are not a record.
    pub why: String,
}

/// The parsed content of a log file.
#[derive(Debug, Clone, PartialEq)]
pub struct Parsed {
    /// The good records, in file order.
    pub records: Vec<LogRecord>,
    /// Length of the good prefix (header and whole records).
    pub good_len: u64,
    /// The torn tail, if any.
    pub tail: Option<Tail>,
}

fn file_header() -> [u8; HEADER_LEN] {
    let mut h = [0u8; HEADER_LEN];
    h[..8].copy_from_slice(&MAGIC);
    h[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    h
}

fn le_u32(b: &[u8]) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[..4]);
    u32::from_le_bytes(a)
}

/// Parses the bytes of a log file (`path` only names it in errors). Never modifies
/// anything.
pub fn parse(bytes: &[u8], path: &Path) -> Result<Parsed, LogError> {
    let bad_header = |why: String| LogError::BadHeader {
        path: path.display().to_string(),
        why,
    };
    if bytes.len() < HEADER_LEN {
        return Err(bad_header(format!(
            "{} bytes, shorter than the {HEADER_LEN}-byte header",
            bytes.len()
        )));
    }
    if bytes[..8] != MAGIC {
        return Err(bad_header("bad magic".into()));
    }
    let version = le_u32(&bytes[8..12]);
    if version != FORMAT_VERSION {
        return Err(bad_header(format!(
            "format version {version}, this build reads {FORMAT_VERSION}"
        )));
    }
    let mut records = Vec::new();
    let mut off = HEADER_LEN;
    let total = bytes.len();
    let tail = |off: usize, why: String| Tail {
        offset: off as u64,
        len: (total - off) as u64,
        why,
    };
    while off < total {
        let rest = &bytes[off..];
        let index = records.len() as u64;
        let corrupt = |why: String| LogError::Corrupt {
            path: path.display().to_string(),
            index,
            offset: off as u64,
            why,
        };
        // A zero length field starts either zero fill (the file grew but the data never
        // made it to disk) or damage; only a scan to the end tells which.
        if (rest.len() < FRAME_LEN || rest[..4] == [0; 4]) && rest.iter().all(|&b| b == 0) {
            return Ok(Parsed {
                records,
                good_len: off as u64,
                tail: Some(tail(off, format!("{} zero bytes", rest.len()))),
            });
        }
        if rest.len() < FRAME_LEN {
            return Ok(Parsed {
                records,
                good_len: off as u64,
                tail: Some(tail(off, format!("{} bytes, a partial frame", rest.len()))),
            });
        }
        let len = le_u32(&rest[0..4]) as usize;
        let stored_crc = le_u32(&rest[4..8]);
        if len == 0 || len > MAX_BODY_LEN {
            return Err(corrupt(format!(
                "length field {len} outside 1..={MAX_BODY_LEN}"
            )));
        }
        let end = FRAME_LEN + len;
        if rest.len() < end {
            return Ok(Parsed {
                records,
                good_len: off as u64,
                tail: Some(tail(
                    off,
                    format!(
                        "a record of {len} bytes with only {} present",
                        rest.len() - FRAME_LEN
                    ),
                )),
            });
        }
        let body = &rest[FRAME_LEN..end];
        let crc = crc32fast::hash(body);
        let is_last = rest.len() == end;
        if crc != stored_crc {
            let why = format!("checksum stored {stored_crc:08x}, computed {crc:08x}");
            if is_last {
                return Ok(Parsed {
                    records,
                    good_len: off as u64,
                    tail: Some(tail(off, format!("last record torn: {why}"))),
                });
            }
            return Err(corrupt(why));
        }
        let cfg = bincode::config::standard().with_limit::<MAX_BODY_LEN>();
        let (rec, used): (LogRecord, usize) = bincode::serde::decode_from_slice(body, cfg)
            .map_err(|e| corrupt(format!("checksum good but the body does not decode: {e}")))?;
        if used != len {
            return Err(corrupt(format!(
                "body decodes from {used} of its {len} bytes"
            )));
        }
        records.push(rec);
        off += end;
    }
    Ok(Parsed {
        records,
        good_len: off as u64,
        tail: None,
    })
}

/// Reads and parses a log file without changing it (for replay and tests).
pub fn read(path: &Path) -> Result<Parsed, LogError> {
    let bytes = std::fs::read(path).map_err(file_error("reading", path))?;
    parse(&bytes, path)
}

/// What [`TransitionLog::open`] found.
#[derive(Debug)]
pub struct Opened {
    /// The log, positioned for appending.
    pub log: TransitionLog,
    /// Every stored record in file order.
    pub records: Vec<LogRecord>,
    /// A torn tail that was cut off, and where its bytes were saved.
    pub cut: Option<(Tail, PathBuf)>,
    /// True when the file did not exist and was created.
    pub created: bool,
}

/// The open log, exclusively locked, appending.
#[derive(Debug)]
pub struct TransitionLog {
    path: PathBuf,
    file: File,
    /// Length of the durable-or-written good prefix.
    len: u64,
    records: u64,
    /// Bytes appended since the last sync.
    unsynced: bool,
}

fn sync_dir(dir: &Path) -> Result<(), LogError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(file_error("syncing directory", dir))?;
    Ok(())
}

fn free_tail_path(path: &Path) -> PathBuf {
    let mut n = 1u32;
    loop {
        let mut name = path.as_os_str().to_owned();
        name.push(format!(".tail-{n}"));
        let p = PathBuf::from(name);
        if !p.exists() {
            return p;
        }
        n += 1;
    }
}

impl TransitionLog {
    /// Opens (or creates) `<dir>/transitions.log`, takes an exclusive lock on it, reads
    /// every record, and cuts a torn tail (saving its bytes next to the log first).
    /// Corruption in the middle is an error and leaves the file untouched.
    pub fn open(dir: &Path) -> Result<Opened, LogError> {
        let path = dir.join(LOG_FILE);
        let created = !path.exists();
        if created {
            // Create through a temporary file and a rename, so a crash never leaves a
            // log with a partial header.
            let tmp = dir.join(format!("{LOG_FILE}.new"));
            let mut f = File::create(&tmp).map_err(file_error("creating", &tmp))?;
            f.write_all(&file_header())
                .and_then(|_| f.sync_all())
                .map_err(file_error("writing", &tmp))?;
            std::fs::rename(&tmp, &path).map_err(file_error("renaming", &tmp))?;
            sync_dir(dir)?;
        }
        let file = OpenOptions::new()
            .read(true)
            .append(true)
            .open(&path)
            .map_err(file_error("opening", &path))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(LogError::Locked {
                    path: path.display().to_string(),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(file_error("locking", &path)(e).into());
            }
        }
        let bytes = std::fs::read(&path).map_err(file_error("reading", &path))?;
        let parsed = parse(&bytes, &path)?;
        let mut cut = None;
        if let Some(t) = &parsed.tail {
            let keep = free_tail_path(&path);
            let mut f = File::create_new(&keep).map_err(file_error("creating", &keep))?;
            f.write_all(&bytes[t.offset as usize..])
                .and_then(|_| f.sync_all())
                .map_err(file_error("writing", &keep))?;
            sync_dir(dir)?;
            file.set_len(parsed.good_len)
                .and_then(|_| file.sync_all())
                .map_err(file_error("truncating", &path))?;
            cut = Some((t.clone(), keep));
        }
        let records = parsed.records;
        Ok(Opened {
            log: TransitionLog {
                path,
                file,
                len: parsed.good_len,
                records: records.len() as u64,
                unsynced: false,
            },
            records,
            cut,
            created,
        })
    }

    /// Appends one record (not yet durable: call [`sync`](Self::sync) before acking). On
    /// a failed write the file is cut back to its last good length, so a later append
    /// never follows garbage.
    pub fn append(&mut self, rec: &LogRecord) -> Result<(), LogError> {
        let bytes = rec.encode()?;
        if let Err(e) = self.file.write_all(&bytes) {
            let _ = self.file.set_len(self.len);
            return Err(file_error("appending to", &self.path)(e).into());
        }
        self.len += bytes.len() as u64;
        self.records += 1;
        self.unsynced = true;
        Ok(())
    }

    /// Makes everything appended so far durable (`fdatasync`).
    pub fn sync(&mut self) -> Result<(), LogError> {
        tasklevel_process::journal::sync_appends(&self.file, &mut self.unsynced)
            .map_err(file_error("syncing", &self.path))?;
        Ok(())
    }

    /// Records in the log.
    pub fn records(&self) -> u64 {
        self.records
    }

    /// Bytes in the log.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// True when the log holds no record.
    pub fn is_empty(&self) -> bool {
        self.records == 0
    }

    /// Path of the file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A scratch directory removed on drop.
    pub(crate) struct Scratch(pub PathBuf);

    impl Scratch {
        pub(crate) fn new(tag: &str) -> Self {
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos())
                .unwrap_or(0);
            let p = std::env::temp_dir()
                .join(format!("tl-learner-{tag}-{}-{nanos}", std::process::id()));
            std::fs::create_dir_all(&p).expect("scratch dir");
            Self(p)
        }
    }

    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    pub(crate) fn record(i: u64) -> LogRecord {
        let x = i as f64;
        LogRecord {
            source: 1,
            seq: i,
            episode: i / 4,
            stage: (i % 4) as u32,
            sim_time: 0.5 * x,
            state: vec![x, -x, 0.25 * x],
            action: vec![1.0 / (x + 1.0)],
            next_state: vec![x.sin(), x.cos(), 3.0, 4.0, 5.0],
        }
    }

    fn write_records(dir: &Path, n: u64) -> Vec<LogRecord> {
        let mut o = TransitionLog::open(dir).expect("open");
        assert!(o.created);
        let recs: Vec<_> = (0..n).map(record).collect();
        for r in &recs {
            o.log.append(r).expect("append");
        }
        o.log.sync().expect("sync");
        recs
    }

    #[test]
    fn written_records_read_back_identical() {
        let s = Scratch::new("rw");
        let recs = write_records(&s.0, 20);
        let o = TransitionLog::open(&s.0).expect("reopen");
        assert!(!o.created && o.cut.is_none());
        assert_eq!(o.records, recs);
        assert_eq!(o.log.records(), 20);
        let p = read(&s.0.join(LOG_FILE)).expect("read");
        assert_eq!(p.records, recs);
        assert_eq!(
            p.good_len,
            std::fs::metadata(s.0.join(LOG_FILE)).expect("md").len()
        );
    }

    #[test]
    fn appending_after_reopen_continues_the_log() {
        let s = Scratch::new("append");
        let mut recs = write_records(&s.0, 3);
        {
            let mut o = TransitionLog::open(&s.0).expect("reopen");
            recs.push(record(3));
            o.log.append(&recs[3]).expect("append");
            o.log.sync().expect("sync");
        }
        assert_eq!(read(&s.0.join(LOG_FILE)).expect("read").records, recs);
    }

    #[test]
    fn a_second_opener_is_refused_while_the_first_holds_the_lock() {
        let s = Scratch::new("lock");
        let _first = TransitionLog::open(&s.0).expect("open");
        let err = TransitionLog::open(&s.0).expect_err("locked");
        assert!(matches!(err, LogError::Locked { .. }), "{err}");
    }

    #[test]
    fn a_truncated_tail_is_cut_and_kept_aside() {
        let s = Scratch::new("tail");
        let recs = write_records(&s.0, 5);
        let path = s.0.join(LOG_FILE);
        let full = std::fs::read(&path).expect("read");
        let last_len = recs[4].encode().expect("enc").len();
        for cut_at in [1usize, FRAME_LEN - 1, FRAME_LEN + 3, last_len - 1] {
            let good = full.len() - last_len;
            std::fs::write(&path, &full[..good + cut_at]).expect("write");
            let o = TransitionLog::open(&s.0).expect("open cuts the tail");
            assert_eq!(o.records, recs[..4].to_vec(), "cut at {cut_at}");
            let (tail, kept) = o.cut.clone().expect("a tail was cut");
            assert_eq!(tail.offset, good as u64);
            assert_eq!(tail.len, cut_at as u64);
            assert_eq!(
                std::fs::read(&kept).expect("kept"),
                full[good..good + cut_at].to_vec()
            );
            assert_eq!(std::fs::metadata(&path).expect("md").len(), good as u64);
            drop(o);
            std::fs::remove_file(&kept).expect("rm");
            // the cut log is a good log again: append works and reads back
            let mut o = TransitionLog::open(&s.0).expect("reopen");
            assert!(o.cut.is_none());
            o.log.append(&recs[4]).expect("append");
            o.log.sync().expect("sync");
            drop(o);
            assert_eq!(read(&path).expect("read").records, recs);
        }
    }

    #[test]
    fn a_crash_at_any_byte_keeps_every_whole_record_before_it() {
        let s = Scratch::new("every");
        let recs = write_records(&s.0, 4);
        let path = s.0.join(LOG_FILE);
        let full = std::fs::read(&path).expect("read");
        // Record boundaries: after the header and after each record.
        let mut ends = vec![HEADER_LEN];
        for r in &recs {
            ends.push(ends[ends.len() - 1] + r.encode().expect("enc").len());
        }
        assert_eq!(ends[recs.len()], full.len());
        for cut in HEADER_LEN..=full.len() {
            let whole = ends.iter().filter(|&&e| e <= cut).count() - 1;
            let p = parse(&full[..cut], &path).expect("a torn tail is never an error");
            assert_eq!(p.records, recs[..whole].to_vec(), "cut at byte {cut}");
            assert_eq!(p.good_len as usize, ends[whole], "cut at byte {cut}");
            assert_eq!(p.tail.is_some(), cut != ends[whole], "cut at byte {cut}");
        }
        // The same through open (which cuts the file and keeps the tail aside), at one
        // offset inside each record.
        for (i, w) in ends.windows(2).enumerate() {
            let cut = (w[0] + w[1]) / 2;
            std::fs::write(&path, &full[..cut]).expect("write");
            let o = TransitionLog::open(&s.0).expect("open");
            assert_eq!(o.records, recs[..i].to_vec());
            let (_, kept) = o.cut.clone().expect("cut");
            assert_eq!(
                std::fs::read(&kept).expect("kept"),
                full[w[0]..cut].to_vec()
            );
            assert_eq!(std::fs::metadata(&path).expect("md").len() as usize, w[0]);
            drop(o);
            std::fs::remove_file(&kept).expect("rm");
        }
    }

    #[test]
    fn a_torn_last_record_with_bad_crc_or_zero_fill_is_cut() {
        let s = Scratch::new("torn");
        let recs = write_records(&s.0, 3);
        let path = s.0.join(LOG_FILE);
        let full = std::fs::read(&path).expect("read");
        // bad crc in the last record
        let mut b = full.clone();
        let n = b.len();
        b[n - 2] ^= 0x40;
        std::fs::write(&path, &b).expect("write");
        let o = TransitionLog::open(&s.0).expect("open");
        assert_eq!(o.records, recs[..2].to_vec());
        assert!(o.cut.as_ref().is_some_and(|(t, _)| t.why.contains("torn")));
        drop(o);
        // zero fill after good records (size extended, data never written)
        let mut b = full.clone();
        b.extend_from_slice(&[0u8; 100]);
        std::fs::write(&path, &b).expect("write");
        let o = TransitionLog::open(&s.0).expect("open");
        assert_eq!(o.records, recs);
        assert_eq!(o.cut.as_ref().map(|(t, _)| t.len), Some(100));
        // two tails kept under two names
        let tails = std::fs::read_dir(&s.0)
            .expect("ls")
            .filter(|e| {
                e.as_ref()
                    .is_ok_and(|e| e.file_name().to_string_lossy().contains(".tail-"))
            })
            .count();
        assert_eq!(tails, 2);
    }

    #[test]
    fn a_bit_flip_in_the_middle_is_refused_with_offset_and_the_file_is_untouched() {
        let s = Scratch::new("flip");
        let recs = write_records(&s.0, 6);
        let path = s.0.join(LOG_FILE);
        let full = std::fs::read(&path).expect("read");
        let len0 = recs[0].encode().expect("enc").len();
        let len1 = recs[1].encode().expect("enc").len();
        let rec2_off = HEADER_LEN + len0 + len1;
        // flip a bit in the body of record 2 and, separately, in its length field
        for (pos, what) in [
            (rec2_off + FRAME_LEN + 5, "checksum"),
            (rec2_off + 1, "length field"),
        ] {
            let mut b = full.clone();
            b[pos] ^= 0x10;
            std::fs::write(&path, &b).expect("write");
            let err = TransitionLog::open(&s.0).expect_err("corrupt");
            let msg = err.to_string();
            assert!(
                matches!(err, LogError::Corrupt { index: 2, offset, .. } if offset == rec2_off as u64),
                "{msg}"
            );
            assert!(msg.contains(&format!("offset {rec2_off}")), "{msg}");
            assert!(msg.contains("record 2"), "{msg}");
            assert!(msg.contains(what), "{msg}");
            assert_eq!(std::fs::read(&path).expect("read"), b, "file changed");
            let files = std::fs::read_dir(&s.0).expect("ls").count();
            assert_eq!(files, 1, "nothing written next to the log");
            assert!(read(&path).is_err());
        }
    }

    #[test]
    fn a_bad_header_is_refused() {
        let s = Scratch::new("hdr");
        let path = s.0.join(LOG_FILE);
        std::fs::write(&path, b"not a log at all, clearly").expect("write");
        assert!(matches!(
            TransitionLog::open(&s.0),
            Err(LogError::BadHeader { .. })
        ));
        let mut h = file_header().to_vec();
        h[8] = 9;
        std::fs::write(&path, &h).expect("write");
        let err = TransitionLog::open(&s.0).expect_err("version");
        assert!(err.to_string().contains("version 9"), "{err}");
    }
}
