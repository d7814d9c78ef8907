//! One run from start to end: setup ([`setup`]: flags, run directory, configs, CSV,
//! progress bar), the processes started and watched ([`watch`]), then teardown (every
//! process stopped, the bus files removed) and the results (learning curve, summary).

pub(crate) mod setup;
mod watch;

use crate::config::source_id;
use crate::supervise::Supervisor;
use crate::{RunArgs, RunOutcome, chaos, results};
use anyhow::Result;
use std::path::Path;
use std::time::Duration;
use tasklevel_bus::Bus;
use tasklevel_msgs::{EPISODES, EpisodeSummary};
use watch::{Seen, Summaries, Watch};

/// Runs the launch file of `cli` to the end, killing processes on `chaos`'s schedule.
pub(crate) fn run_with(cli: &RunArgs, chaos: Option<&mut chaos::KillPlan>) -> Result<RunOutcome> {
    let launch = setup::load_launch(cli)?;
    let run = launch.run.clone();
    let run_dir = setup::create_run_dir(cli, &run)?;
    let tables = launch.process_tables();
    setup::write_used_config(&run_dir, &launch, &tables)?;

    let prefix = tasklevel_bus::unique_prefix("run");
    let bin_dir = setup::bin_dir(cli)?;
    tracing::info!(run_dir = %run_dir.display(), prefix = %prefix, episodes = run.episodes, "starting run");

    let bus = Bus::open(&prefix, "launcher")?;
    let mut episodes_sub = bus.replaying_subscriber::<EpisodeSummary>(EPISODES)?;
    let (layout, mut csv) = setup::episodes_csv(&run_dir, &run)?;
    let bar = setup::progress_bar(cli.quiet, run.episodes);

    let mut sup = Supervisor::new(&bin_dir, &run_dir, &prefix, bar.clone(), cli.quiet);
    let sources = launch.episode_sources();
    for name in sources
        .iter()
        .filter(|n| crate::config::process_kind(n) == "simulator")
    {
        let mut args = vec!["--source".to_string(), source_id(name).to_string()];
        if !run.lock_step {
            args.push("--free-running".into());
        }
        sup.set_args(name, args);
    }
    for (name, _) in &tables {
        sup.start(name, &[])?;
    }

    let mut seen = Seen::default();
    let result = Watch {
        bus: &bus,
        sup: &mut sup,
        summaries: Summaries {
            sub: &mut episodes_sub,
            layout: &layout,
            csv: &mut csv,
            bar: &bar,
        },
        bar: &bar,
        run_dir: &run_dir,
        sources: &sources,
        episodes: run.episodes,
        max_restarts: cli.max_restarts.unwrap_or(run.max_restarts),
    }
    .run(&mut seen, chaos);
    let restarts = sup.all_restarts();
    bar.finish_and_clear();
    sup.stop_all(Duration::from_secs(10));
    drop(episodes_sub);
    drop(bus);
    finish(&prefix, &run_dir, &seen.rows)?;
    result?;
    if let Some(h) = &run.evaluate
        && !seen.interrupted
    {
        crate::heldout::evaluate_run(&run_dir, h, run.episodes, cli.quiet)?;
    }
    Ok(RunOutcome {
        run_dir,
        rows: seen.rows,
        interrupted: seen.interrupted,
        restarts,
    })
}

/// After every process stopped: removes the run's bus files, plots the learning curve
/// and writes (and prints) the summary table.
fn finish(prefix: &str, run_dir: &Path, rows: &[results::EpisodeRow]) -> Result<()> {
    match tasklevel_bus::remove_bus_files(prefix) {
        Ok(n) => tracing::debug!(removed = n, "bus files removed"),
        Err(e) => tracing::warn!(error = %e, "could not remove bus files"),
    }
    if !rows.is_empty() {
        results::plot_learning_curve(run_dir, rows)?;
    }
    let table = results::summary_table(rows);
    std::fs::write(run_dir.join("summary.txt"), &table)?;
    println!("{table}");
    println!("run directory: {}", run_dir.display());
    Ok(())
}
