//! The held-out learning curve of a run (`[run] evaluate`): after the run, the models
//! the learner kept after every `every` episodes (and the final ones) plan on the same
//! held-out contexts ([`crate::evaluate`]); `heldout.csv` has every context of every
//! evaluation, `heldout-summary.csv` one line per evaluation, and the summary is
//! printed and appended to `summary.txt`.

use crate::config::HeldOutSettings;
use crate::evaluate::{Evaluation, HeldOutSummary, evaluate};
use anyhow::{Context, Result};
use std::fmt::Write as _;
use std::path::Path;
use tasklevel_learner::stage::snapshot_dir_name;

/// File of every held-out context of every evaluation.
pub const HELDOUT_CSV: &str = "heldout.csv";
/// File of one line per evaluation.
pub const HELDOUT_SUMMARY_CSV: &str = "heldout-summary.csv";

/// The columns of [`HELDOUT_SUMMARY_CSV`] after `after_episodes`.
pub const SUMMARY_COLUMNS: [&str; 8] = [
    "contexts",
    "mean_error",
    "mean_spill",
    "max_error",
    "above_015",
    "mean_return",
    "correlation",
    "exploratory",
];

/// One line of [`HELDOUT_SUMMARY_CSV`].
pub fn summary_line(after: u64, s: &HeldOutSummary) -> String {
    format!(
        "{after},{},{},{},{},{},{},{},{}",
        s.contexts,
        s.mean_error,
        s.mean_spill,
        s.max_error,
        s.above_015,
        s.mean_return,
        s.prediction_correlation,
        s.exploratory
    )
}

/// Evaluates the models of `run_dir` (a run of `episodes` episodes) as `settings` say,
/// writes the files, returns one summary per evaluation.
pub fn evaluate_run(
    run_dir: &Path,
    settings: &HeldOutSettings,
    episodes: u64,
    quiet: bool,
) -> Result<Vec<(u64, HeldOutSummary)>> {
    let mut rows = String::new();
    let mut lines = format!("after_episodes,{}\n", SUMMARY_COLUMNS.join(","));
    let mut out = Vec::new();
    for n in settings.points(episodes) {
        // The final models are the snapshot after the last episode, kept or not.
        let snapshot = run_dir.join("models").join(snapshot_dir_name(n));
        let after = snapshot.is_dir().then_some(n);
        let e: Evaluation = evaluate(
            run_dir,
            settings.contexts,
            settings.seed,
            after,
            None,
            false,
            2,
            false,
        )
        .with_context(|| format!("held-out evaluation of the models after {n} episodes"))?;
        let csv = e.csv();
        let mut lines_of = csv.lines();
        if rows.is_empty()
            && let Some(header) = lines_of.next()
        {
            let _ = writeln!(rows, "after_episodes,{header}");
        } else {
            lines_of.next();
        }
        for l in lines_of {
            let _ = writeln!(rows, "{n},{l}");
        }
        let s = e.summary();
        let _ = writeln!(lines, "{}", summary_line(n, &s));
        if !quiet {
            eprintln!(
                "held out after {n} episodes: mean |poured - target| {:.4}, spill {:.4}, \
                 max {:.4}, {} of {} above 0.15",
                s.mean_error, s.mean_spill, s.max_error, s.above_015, s.contexts
            );
        }
        out.push((n, s));
    }
    std::fs::write(run_dir.join(HELDOUT_CSV), rows)?;
    std::fs::write(run_dir.join(HELDOUT_SUMMARY_CSV), &lines)?;
    let mut text = format!(
        "\nheld-out contexts ({} from seed {}): after episodes, mean |p−trg|, spill, max, \
         above 0.15\n",
        settings.contexts, settings.seed
    );
    for (n, s) in &out {
        let _ = writeln!(
            text,
            "{n:>8} {:>10.4} {:>10.4} {:>10.4} {:>6}",
            s.mean_error, s.mean_spill, s.max_error, s.above_015
        );
    }
    let summary = run_dir.join("summary.txt");
    let mut all = std::fs::read_to_string(&summary).unwrap_or_default();
    all.push_str(&text);
    std::fs::write(&summary, all)?;
    println!("{text}");
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_points_are_every_k_episodes_and_the_end() {
        let h = HeldOutSettings {
            every: 20,
            ..HeldOutSettings::default()
        };
        assert_eq!(h.points(100), vec![20, 40, 60, 80, 100]);
        assert_eq!(h.points(50), vec![20, 40, 50]);
        assert_eq!(h.points(10), vec![10]);
        assert_eq!(HeldOutSettings::default().points(60), vec![60]);
    }
}
