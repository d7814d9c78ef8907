//! A run's setup: the launch file with the flags applied and checked, the run directory
//! with the configs used, the episodes.csv writer and the progress bar.

use crate::RunArgs;
use crate::config::{LaunchFile, RunSettings};
use crate::results::{CsvWriter, RowLayout};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

/// The launch file of `cli` with its flags applied, validated, and every process table
/// checked as its process will (before anything exists on disk).
pub(crate) fn load_launch(cli: &RunArgs) -> Result<LaunchFile> {
    let mut launch = LaunchFile::load(&cli.launch_file)?;
    let r = &mut launch.run;
    if let Some(v) = cli.seed {
        r.seed = v;
    }
    if let Some(v) = cli.episodes {
        r.episodes = v;
    }
    if let Some(v) = cli.model {
        r.model = v;
    }
    if let Some(v) = cli.feature_set {
        r.feature_set = v;
    }
    if let Some(v) = cli.target {
        r.target = v;
    }
    if let Some(v) = cli.lock_step {
        r.lock_step = v;
    }
    launch.validate()?;
    launch.choose_host(cli.host.as_deref())?;
    launch.check_process_tables()?;
    Ok(launch)
}

/// Creates the run directory (`--run-dir`, or `<runs_dir>/<name>-seed<seed>-<unix time>`)
/// with its `logs/`; its canonical path.
pub(super) fn create_run_dir(cli: &RunArgs, run: &RunSettings) -> Result<PathBuf> {
    let run_dir = cli.run_dir.clone().unwrap_or_else(|| {
        run.runs_dir.join(format!(
            "{}-seed{}-{}",
            run.name,
            run.seed,
            crate::unix_time()
        ))
    });
    std::fs::create_dir_all(run_dir.join("logs"))
        .with_context(|| format!("creating run directory {}", run_dir.display()))?;
    Ok(run_dir.canonicalize()?)
}

/// The launch file as a run uses it: the `[run]` table and every process table with the
/// run-level keys filled in (what `launch.toml` of the run directory holds).
pub(crate) fn used_config_toml(
    launch: &LaunchFile,
    tables: &[(String, toml::Table)],
) -> Result<String> {
    let mut all = toml::Table::new();
    all.insert(
        "run".into(),
        toml::Value::try_from(&launch.run).context("serialising [run]")?,
    );
    if !launch.hosts.is_empty() {
        all.insert(
            "hosts".into(),
            toml::Value::try_from(&launch.hosts).context("serialising [hosts]")?,
        );
    }
    for (name, t) in tables {
        all.insert(name.clone(), toml::Value::Table(t.clone()));
    }
    Ok(toml::to_string_pretty(&all)?)
}

/// Writes `<process>.toml` for every process and `launch.toml` (the `[run]` table and
/// every process table as used) to the run directory.
pub(super) fn write_used_config(
    run_dir: &Path,
    launch: &LaunchFile,
    tables: &[(String, toml::Table)],
) -> Result<()> {
    for (name, t) in tables {
        std::fs::write(
            run_dir.join(format!("{name}.toml")),
            toml::to_string_pretty(t)?,
        )?;
    }
    std::fs::write(
        run_dir.join("launch.toml"),
        used_config_toml(launch, tables)?,
    )?;
    Ok(())
}

/// Directory of the process binaries: `--bin-dir`, or the launcher's own.
pub(super) fn bin_dir(cli: &RunArgs) -> Result<PathBuf> {
    Ok(match &cli.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("launcher binary has no directory")?
            .to_path_buf(),
    })
}

/// The rows' layout (decision stages with their action dimensions, x0's dimension),
/// and episodes.csv created in `run_dir` with a column per action and x0 component.
pub(super) fn episodes_csv(
    run_dir: &Path,
    run: &crate::config::RunSettings,
) -> Result<(RowLayout, CsvWriter)> {
    let feature_set = run.feature_set;
    let spec = run.spec();
    let decision: Vec<(usize, usize)> = spec
        .decision_stages()
        .into_iter()
        .map(|n| (n, spec.stages[n].action_dim))
        .collect();
    let action_names: Vec<String> = decision
        .iter()
        .flat_map(|&(n, _)| spec.stages[n].action_names.clone())
        .collect();
    let x0_names = feature_set.feature_names(0)?;
    let csv = CsvWriter::create(&run_dir.join("episodes.csv"), &action_names, &x0_names)?;
    Ok((
        RowLayout {
            decision,
            models: spec.stages.len(),
            x0_dim: x0_names.len(),
        },
        csv,
    ))
}

/// The episode progress bar (hidden when `quiet`).
pub(super) fn progress_bar(quiet: bool, episodes: u64) -> ProgressBar {
    if quiet {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(episodes);
        b.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} episodes  {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b
    }
}
