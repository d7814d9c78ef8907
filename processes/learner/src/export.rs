//! `learner --export RUN_DIR`: the run's transition log as CSV, one row per stored
//! transition (episode, stage, source, seq, sim_time, x…, a…, y…), for pandas and
//! spreadsheets. Columns are padded to the widest stage; a stage's unused cells are
//! empty.

use crate::transitions_log::{self, LogError, LogRecord};
use std::fmt::Write as _;
use std::path::Path;

/// The CSV text of `records`.
pub fn to_csv(records: &[LogRecord]) -> String {
    let width = |f: fn(&LogRecord) -> usize| records.iter().map(f).max().unwrap_or(0);
    let (nx, na, ny) = (
        width(|r| r.state.len()),
        width(|r| r.action.len()),
        width(|r| r.next_state.len()),
    );
    let mut out = String::from("episode,stage,source,seq,sim_time");
    for (prefix, n) in [("x", nx), ("a", na), ("y", ny)] {
        for i in 0..n {
            let _ = write!(out, ",{prefix}{i}");
        }
    }
    out.push('\n');
    for r in records {
        let _ = write!(
            out,
            "{},{},{},{},{:?}",
            r.episode, r.stage, r.source, r.seq, r.sim_time
        );
        for (v, n) in [(&r.state, nx), (&r.action, na), (&r.next_state, ny)] {
            for i in 0..n {
                out.push(',');
                if let Some(x) = v.get(i) {
                    let _ = write!(out, "{x:?}");
                }
            }
        }
        out.push('\n');
    }
    out
}

/// Reads `RUN_DIR/transitions.log`, or the log file itself when `run_dir` is a file (a
/// torn tail is left out, as a restart would).
pub fn read_records(run_dir: &Path) -> Result<Vec<LogRecord>, LogError> {
    let file = if run_dir.is_file() {
        run_dir.to_path_buf()
    } else {
        run_dir.join(transitions_log::LOG_FILE)
    };
    Ok(transitions_log::read(&file)?.records)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(stage: u32, x: &[f64], a: &[f64], y: &[f64]) -> LogRecord {
        LogRecord {
            source: 1,
            seq: u64::from(stage),
            episode: 0,
            stage,
            sim_time: 0.5,
            state: x.to_vec(),
            action: a.to_vec(),
            next_state: y.to_vec(),
        }
    }

    #[test]
    fn rows_are_padded_to_the_widest_stage() {
        let csv = to_csv(&[
            rec(0, &[0.1, 0.2], &[0.5], &[0.1, 0.2, 0.3]),
            rec(3, &[1.0, 2.0, 3.0, 4.0], &[], &[0.5, 0.25]),
        ]);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "episode,stage,source,seq,sim_time,x0,x1,x2,x3,a0,y0,y1,y2"
        );
        assert_eq!(lines[1], "0,0,1,0,0.5,0.1,0.2,,,0.5,0.1,0.2,0.3");
        assert_eq!(lines[2], "0,3,1,3,0.5,1.0,2.0,3.0,4.0,,0.5,0.25,");
        assert!(lines.iter().all(|l| l.split(',').count() == 13));
    }
}
