//! The study's report files: all episodes, one row per run, and the per-config summary
//! (CSV and the printed table).

use super::metrics::{ConfigSummary, HeldOutMetrics, METRICS, RunMetrics, Spread};
use super::runner::{RunResult, RunStatus};
use super::table::CsvTable;
use anyhow::{Context, Result};
use std::fmt::Write as _;
use std::path::Path;

/// A run that completed, with its episodes and metrics.
#[derive(Debug, Clone)]
pub struct CompletedRun {
    /// Config name.
    pub config: String,
    /// Seed of the run.
    pub seed: u64,
    /// Its episodes.csv.
    pub episodes: CsvTable,
    /// Its metrics (the "last" ones over the study's `last` episodes).
    pub metrics: RunMetrics,
    /// Its held-out evaluations, one per `after_episodes` (empty without `[run]
    /// evaluate`).
    pub heldout: Vec<HeldOutMetrics>,
}

/// `heldout.csv`: every held-out evaluation of every completed run (none without
/// `[run] evaluate`).
pub fn write_heldout(path: &Path, runs: &[CompletedRun]) -> Result<()> {
    let mut out =
        String::from("config,seed,after_episodes,mean_error,mean_spill,max_error,above_015\n");
    for r in runs {
        for h in &r.heldout {
            writeln!(
                out,
                "{},{},{},{},{},{},{}",
                r.config, r.seed, h.after_episodes, h.error, h.spill, h.max_error, h.above_015
            )?;
        }
    }
    write(path, &out)
}

/// The held-out learning curves as text: per config and number of episodes learned
/// from, the mean over seeds of the held-out mean |poured − target| (and its largest
/// error, contexts above 0.15); empty without held-out evaluations.
pub fn heldout_text(runs: &[CompletedRun], configs: &[ConfigReport]) -> String {
    let mut out = String::new();
    if runs.iter().all(|r| r.heldout.is_empty()) {
        return out;
    }
    let _ = writeln!(
        out,
        "\nheld-out contexts, mean over seeds: after episodes  mean |poured − target|  \
         mean spill  mean of max  contexts above 0.15 (sum)"
    );
    for c in configs {
        let mine: Vec<&CompletedRun> = runs.iter().filter(|r| r.config == c.config).collect();
        let mut points: Vec<u64> = mine
            .iter()
            .flat_map(|r| r.heldout.iter().map(|h| h.after_episodes))
            .collect();
        points.sort_unstable();
        points.dedup();
        for n in points {
            let at: Vec<&HeldOutMetrics> = mine
                .iter()
                .filter_map(|r| r.heldout.iter().find(|h| h.after_episodes == n))
                .collect();
            let k = at.len().max(1) as f64;
            let mean = |f: fn(&HeldOutMetrics) -> f64| at.iter().map(|h| f(h)).sum::<f64>() / k;
            let _ = writeln!(
                out,
                "  {:<24} {n:>4} {:>10.4} {:>10.4} {:>10.4} {:>6}",
                c.config,
                mean(|h| h.error),
                mean(|h| h.spill),
                mean(|h| h.max_error),
                at.iter().map(|h| h.above_015).sum::<f64>()
            );
        }
    }
    out
}

/// A config's summary with the runs behind it.
#[derive(Debug, Clone)]
pub struct ConfigReport {
    /// Config name.
    pub config: String,
    /// The metrics of its completed runs, summarised over seeds.
    pub summary: ConfigSummary,
    /// Runs of this config that did not complete, with how they ended and their log.
    pub not_completed: Vec<RunResult>,
}

/// A number in a report CSV: full precision, empty when undefined.
fn cell(v: f64) -> String {
    if v.is_nan() {
        String::new()
    } else {
        format!("{v:?}")
    }
}

fn write(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// `episodes.csv` of all completed runs: `config,seed,` then the runs' own columns (their
/// union, in order of appearance; a column a run lacks stays empty).
pub fn write_episodes(path: &Path, runs: &[CompletedRun]) -> Result<()> {
    let mut columns: Vec<&str> = Vec::new();
    for r in runs {
        for h in &r.episodes.header {
            if !columns.contains(&h.as_str()) {
                columns.push(h);
            }
        }
    }
    let mut out = format!("config,seed,{}\n", columns.join(","));
    for r in runs {
        let at: Vec<Option<usize>> = columns
            .iter()
            .map(|c| r.episodes.header.iter().position(|h| h == c))
            .collect();
        for row in &r.episodes.rows {
            let cells: Vec<&str> = at
                .iter()
                .map(|i| i.map_or("", |i| row[i].as_str()))
                .collect();
            writeln!(out, "{},{},{}", r.config, r.seed, cells.join(","))?;
        }
    }
    write(path, &out)
}

fn status_word(s: &RunStatus) -> (&'static str, String) {
    match s {
        RunStatus::Completed => ("completed", String::new()),
        RunStatus::Failed(why) => ("failed", why.clone()),
        RunStatus::Interrupted => ("interrupted", String::new()),
        RunStatus::NotStarted => ("not-started", String::new()),
    }
}

/// `runs.csv`: one row per run with its status, metrics (empty unless it completed;
/// `settled` is "never" when the run never settled), wall time and paths relative to
/// `report_dir`.
pub fn write_runs(
    path: &Path,
    report_dir: &Path,
    results: &[RunResult],
    completed: &[CompletedRun],
) -> Result<()> {
    let mut out = String::from("config,seed,status,why,episodes,last_n,");
    for m in METRICS {
        write!(out, "{},", m.key)?;
    }
    out.push_str("wall_s,run_dir,log\n");
    for r in results {
        let (status, why) = status_word(&r.status);
        let m = completed
            .iter()
            .find(|c| c.config == r.spec.config && c.seed == r.spec.seed)
            .map(|c| c.metrics);
        write!(out, "{},{},{status},{why},", r.spec.config, r.spec.seed)?;
        match m {
            Some(m) => {
                write!(out, "{},{},", m.episodes, m.last_n)?;
                for metric in METRICS {
                    if metric.key == "settled" && m.settled_at.is_none() {
                        out.push_str("never,");
                    } else {
                        write!(out, "{},", cell((metric.value)(&m)))?;
                    }
                }
            }
            None => out.push_str(&",".repeat(2 + METRICS.len())),
        }
        let rel = |p: &Path| {
            p.strip_prefix(report_dir)
                .unwrap_or(p)
                .display()
                .to_string()
        };
        writeln!(
            out,
            "{:.1},{},{}",
            r.wall.as_secs_f64(),
            rel(&r.spec.run_dir),
            rel(&r.spec.log_path())
        )?;
    }
    write(path, &out)
}

/// `summary.csv`: per config, runs summarised and failed, then mean, sd, min and max of
/// every metric over seeds, and how many runs never settled.
pub fn write_summary_csv(
    path: &Path,
    episodes: u64,
    last: usize,
    configs: &[ConfigReport],
) -> Result<()> {
    let mut out = String::from("config,runs,not_completed,episodes,last_n,");
    for m in METRICS {
        for s in ["mean", "sd", "min", "max"] {
            write!(out, "{}_{s},", m.key)?;
        }
    }
    out.push_str("settled_never\n");
    for c in configs {
        write!(
            out,
            "{},{},{},{episodes},{},",
            c.config,
            c.summary.runs,
            c.not_completed.len(),
            last
        )?;
        for s in &c.summary.spreads {
            write!(
                out,
                "{},{},{},{},",
                cell(s.mean),
                cell(s.sd),
                cell(s.min),
                cell(s.max)
            )?;
        }
        writeln!(out, "{}", c.summary.never_settled)?;
    }
    write(path, &out)
}

fn num(v: f64) -> String {
    if v.is_nan() {
        "–".into()
    } else {
        format!("{v:.4}")
    }
}

/// The printed summary (also `summary.txt`).
pub fn summary_text(
    name: &str,
    seeds: &[u64],
    episodes: u64,
    last: usize,
    configs: &[ConfigReport],
) -> String {
    let n = last;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "study {name}: {} configs × {} seeds ({}) × {episodes} episodes; last-{n} = episodes {}–{}",
        configs.len(),
        seeds.len(),
        seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(","),
        episodes as usize - n,
        episodes.saturating_sub(1)
    );
    let _ = writeln!(
        out,
        "mean, sd, min and max over the completed runs; a run that never settles counts as {episodes}"
    );
    for c in configs {
        let _ = writeln!(
            out,
            "\n{} ({} of {} runs completed)",
            c.config,
            c.summary.runs,
            c.summary.runs + c.not_completed.len()
        );
        for r in &c.not_completed {
            let (status, why) = status_word(&r.status);
            let why = if why.is_empty() {
                String::new()
            } else {
                format!(" ({why})")
            };
            let log = if r.status == RunStatus::NotStarted {
                String::new()
            } else {
                format!(": see {}", r.spec.log_path().display())
            };
            let _ = writeln!(out, "  {} {status}{why}{log}", r.spec.name());
        }
        if c.summary.runs == 0 {
            continue;
        }
        let _ = writeln!(
            out,
            "  {:<40} {:>10} {:>10} {:>10} {:>10}",
            "metric", "mean", "sd", "min", "max"
        );
        for (m, s) in METRICS.iter().zip(&c.summary.spreads) {
            let label = m.label.replace("last-N", &format!("last-{n}"));
            let Spread { mean, sd, min, max } = *s;
            if m.key.starts_with("heldout") && mean.is_nan() {
                // The runs made no held-out evaluation.
                continue;
            }
            let (lo, hi) = if m.key == "settled" {
                let never = |v: f64| c.summary.never_settled > 0 && v >= episodes as f64;
                (
                    if never(min) { "never".into() } else { num(min) },
                    if never(max) { "never".into() } else { num(max) },
                )
            } else {
                (num(min), num(max))
            };
            let _ = write!(
                out,
                "  {label:<40} {:>10} {:>10} {lo:>10} {hi:>10}",
                num(mean),
                num(sd)
            );
            if m.key == "settled" {
                let _ = write!(
                    out,
                    "  ({} of {} never)",
                    c.summary.never_settled, c.summary.runs
                );
            }
            out.push('\n');
        }
    }
    out
}
