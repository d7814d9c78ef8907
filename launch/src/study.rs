//! `launcher study`: runs every config of a study file over its seeds as ordinary
//! launcher runs and writes a report that compares the configs.
//!
//! - [`spec`]: the study file, merged onto the base launch file and checked up front.
//! - [`runner`]: the child launchers, K at a time, progress, clean stop on Ctrl-C.
//! - [`metrics`]: the learning metrics of a run and their spread over seeds.
//! - [`report`], [`curves`], [`table`]: the report's CSV files, table and plots.

pub mod curves;
pub mod metrics;
pub mod report;
pub mod runner;
pub mod spec;
pub mod table;

use anyhow::{Context, Result, bail};
use report::{CompletedRun, ConfigReport};
use runner::{RunResult, RunSpec, RunStatus};
use spec::{SettingsOverride, Study};
use std::path::{Path, PathBuf};
use table::CsvTable;

/// Where a bare study name is looked up.
pub const STUDIES_DIR: &str = "launch/studies";

/// The flags of `launcher study`.
#[derive(Debug, Clone, clap::Args)]
pub struct StudyArgs {
    /// Study file, or the name of one in launch/studies/ (NAME means launch/studies/NAME.toml).
    #[arg(value_name = "NAME_OR_FILE")]
    pub study: String,
    /// Seeds to run, comma-separated, e.g. 1,2,3 (overrides `[study]` seeds).
    #[arg(long, value_delimiter = ',')]
    pub seeds: Option<Vec<u64>>,
    /// Episodes per run (overrides `[study]` episodes).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Runs at a time (overrides `[study]` parallel).
    #[arg(long)]
    pub parallel: Option<usize>,
    /// Report directory (default: `<out_dir>/<name>-<unix time>`); must not exist or be empty.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// No progress bar and no line per run; warnings, failures and the summary still print.
    #[arg(short, long)]
    pub quiet: bool,
}

/// What a study leaves behind.
#[derive(Debug, Clone)]
pub struct StudyOutcome {
    /// The report directory (canonical path).
    pub report_dir: PathBuf,
    /// Every run with how it ended: configs in file order, each over the seeds.
    pub results: Vec<RunResult>,
    /// The study was stopped by SIGINT/SIGTERM.
    pub interrupted: bool,
}

/// The study file `arg` names: an existing path, or `launch/studies/<arg>.toml`.
pub fn resolve_study_path(arg: &str) -> Result<PathBuf> {
    let direct = PathBuf::from(arg);
    if direct.is_file() {
        return Ok(direct);
    }
    let named = Path::new(STUDIES_DIR).join(format!("{arg}.toml"));
    if !arg.contains('/') && !arg.ends_with(".toml") && named.is_file() {
        return Ok(named);
    }
    let known: Vec<String> = std::fs::read_dir(STUDIES_DIR)
        .map(|d| {
            d.flatten()
                .filter_map(|e| {
                    let p = e.path();
                    let stem = p.file_stem()?.to_string_lossy().into_owned();
                    (p.extension()? == "toml").then_some(stem)
                })
                .collect()
        })
        .unwrap_or_default();
    bail!(
        "no study file {arg:?} (nor {}); studies in {STUDIES_DIR}: {}",
        named.display(),
        if known.is_empty() {
            "none found (run from the repository root)".to_string()
        } else {
            known.join(", ")
        }
    )
}

fn report_dir(study: &Study, out: Option<&Path>) -> Result<PathBuf> {
    let dir = match out {
        Some(d) => d.to_path_buf(),
        None => {
            study
                .settings
                .out_dir
                .join(format!("{}-{}", study.settings.name, crate::unix_time()))
        }
    };
    if dir.read_dir().is_ok_and(|mut d| d.next().is_some()) {
        bail!("report directory {} exists and is not empty", dir.display());
    }
    std::fs::create_dir_all(dir.join("runs"))
        .with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir.canonicalize()?)
}

/// Writes the study and its generated launch files, and lists its runs.
fn prepare(study: &Study, dir: &Path) -> Result<Vec<RunSpec>> {
    std::fs::write(dir.join("study.toml"), study.to_toml()?)?;
    let configs = dir.join("configs");
    std::fs::create_dir_all(&configs)?;
    for c in &study.configs {
        std::fs::write(
            configs.join(format!("{}.toml", c.spec.name)),
            &c.launch_text,
        )?;
    }
    Ok(study
        .runs()
        .into_iter()
        .map(|(c, seed)| {
            let config = study.configs[c].spec.name.clone();
            RunSpec {
                run_dir: dir.join("runs").join(runner::run_name(&config, seed)),
                launch_file: configs.join(format!("{config}.toml")),
                config,
                seed,
                episodes: study.episodes(),
                last: study.last(),
            }
        })
        .collect())
}

/// Reads the episodes of every completed run and computes its metrics.
fn completed_runs(results: &[RunResult]) -> Result<Vec<CompletedRun>> {
    results
        .iter()
        .filter(|r| r.status == RunStatus::Completed)
        .map(|r| {
            let episodes = CsvTable::read(&r.spec.run_dir.join("episodes.csv"))?;
            let mut metrics = metrics::run_metrics_last(&episodes.outcomes()?, r.spec.last);
            let heldout = metrics::HeldOutMetrics::read_all(&r.spec.run_dir)?;
            metrics.heldout = heldout.last().copied();
            Ok(CompletedRun {
                config: r.spec.config.clone(),
                seed: r.spec.seed,
                episodes,
                metrics,
                heldout,
            })
        })
        .collect()
}

/// Writes every report file and returns the summary text.
fn write_report(
    study: &Study,
    dir: &Path,
    results: &[RunResult],
    completed: &[CompletedRun],
) -> Result<String> {
    report::write_episodes(&dir.join("episodes.csv"), completed)?;
    report::write_runs(&dir.join("runs.csv"), dir, results, completed)?;
    let configs: Vec<ConfigReport> = study
        .configs
        .iter()
        .map(|c| {
            let name = &c.spec.name;
            let runs: Vec<metrics::RunMetrics> = completed
                .iter()
                .filter(|r| &r.config == name)
                .map(|r| r.metrics)
                .collect();
            ConfigReport {
                config: name.clone(),
                summary: metrics::summarise(&runs),
                not_completed: results
                    .iter()
                    .filter(|r| &r.spec.config == name && r.status != RunStatus::Completed)
                    .cloned()
                    .collect(),
            }
        })
        .collect();
    let episodes = study.episodes();
    report::write_summary_csv(&dir.join("summary.csv"), episodes, study.last(), &configs)?;
    let mut text = report::summary_text(
        &study.settings.name,
        &study.settings.seeds,
        episodes,
        study.last(),
        &configs,
    );
    text.push_str(&report::heldout_text(completed, &configs));
    report::write_heldout(&dir.join("heldout.csv"), completed)?;
    std::fs::write(dir.join("summary.txt"), &text)?;
    let curves: Vec<curves::ConfigCurves> = study
        .configs
        .iter()
        .map(|c| curves::ConfigCurves {
            config: &c.spec.name,
            runs: completed
                .iter()
                .filter(|r| r.config == c.spec.name)
                .filter_map(|r| r.episodes.outcomes().ok())
                .collect(),
        })
        .filter(|c| !c.runs.is_empty())
        .collect();
    if !curves.is_empty() {
        curves::plot(dir, &curves)?;
    }
    Ok(text)
}

/// Runs the study `args` names and writes its report. Fails (after writing the report)
/// when a run failed or the study was interrupted.
pub fn run_study(args: &StudyArgs) -> Result<StudyOutcome> {
    let path = resolve_study_path(&args.study)?;
    let over = SettingsOverride {
        seeds: args.seeds.clone(),
        episodes: args.episodes,
        parallel: args.parallel,
    };
    let study = Study::load(&path, &over)?;
    let dir = report_dir(&study, args.out.as_deref())?;
    let specs = prepare(&study, &dir)?;
    tracing::info!(
        study = %study.settings.name,
        runs = specs.len(),
        parallel = study.settings.parallel,
        report = %dir.display(),
        "starting study"
    );
    let exe = std::env::current_exe().context("locating the launcher binary")?;
    let show_bar = !args.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr());
    let (results, interrupted) = runner::run_all(&specs, study.settings.parallel, &exe, show_bar)?;
    let completed = completed_runs(&results)?;
    let text = write_report(&study, &dir, &results, &completed)?;
    println!("{text}");
    println!("report directory: {}", dir.display());
    let not_completed: Vec<String> = results
        .iter()
        .filter(|r| r.status != RunStatus::Completed)
        .map(|r| r.spec.name())
        .collect();
    if interrupted {
        bail!(
            "study interrupted; {} of {} runs completed; partial report in {}",
            completed.len(),
            results.len(),
            dir.display()
        );
    }
    if !not_completed.is_empty() {
        bail!(
            "{} of {} runs failed ({}); report in {}",
            not_completed.len(),
            results.len(),
            not_completed.join(", "),
            dir.display()
        );
    }
    Ok(StudyOutcome {
        report_dir: dir,
        results,
        interrupted,
    })
}
