//! A tiny version of each study behind the paper's claims (2 seeds × 3 episodes through
//! the real binaries): every config of the shipped file starts, runs and is reported, so
//! a study that no longer resolves or whose processes refuse their configs fails here,
//! not after half an hour. The learning itself is judged by the full-size studies.

use anyhow::{Context, Result, ensure};
use std::path::Path;
use std::time::Duration;
use tasklevel_launch::study::spec::{SettingsOverride, Study};
use tasklevel_launch::study::table::CsvTable;
use tasklevel_system_tests::{Harness, bin_path};

const SEEDS: [u64; 2] = [1, 2];
const EPISODES: u64 = 3;

fn run_tiny(name: &str) -> Result<()> {
    let file = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../launch/studies")
        .join(format!("{name}.toml"));
    let over = SettingsOverride {
        seeds: Some(SEEDS.to_vec()),
        episodes: Some(EPISODES),
        parallel: Some(2),
    };
    let study = Study::load(&file, &over)?;
    let h = Harness::new(&format!("tiny{}", &name[..3]), Duration::from_secs(240))?;
    let out = h.dir.join("report");
    let args = [
        "study",
        file.to_str().context("path")?,
        "--seeds",
        "1,2",
        "--episodes",
        "3",
        "--parallel",
        "2",
        "--quiet",
        "--out",
        out.to_str().context("path")?,
    ];
    let mut p = h.spawn_path(&bin_path("launcher")?, "launcher study", &args)?;
    let status = p.wait_exit(h.left())?;
    ensure!(
        status.success(),
        "{name}: study failed ({status}):\n{}",
        p.output()
    );
    let runs = CsvTable::read(&out.join("runs.csv"))?;
    let configs: Vec<&str> = study.configs.iter().map(|c| c.spec.name.as_str()).collect();
    ensure!(
        runs.rows.len() == configs.len() * SEEDS.len(),
        "{name}: {} runs reported for {} configs × {} seeds",
        runs.rows.len(),
        configs.len(),
        SEEDS.len()
    );
    let (config, status) = (runs.column("config")?, runs.column("status")?);
    for row in &runs.rows {
        ensure!(
            configs.contains(&row[config].as_str()) && row[status] == "completed",
            "{name}: run {:?} is {}",
            row[config],
            row[status]
        );
    }
    let episodes = CsvTable::read(&out.join("episodes.csv"))?;
    ensure!(
        episodes.rows.len() == runs.rows.len() * EPISODES as usize,
        "{name}: {} episode rows",
        episodes.rows.len()
    );
    for f in ["summary.txt", "curves.png", "curves.svg"] {
        ensure!(out.join(f).is_file(), "{name}: {f} missing");
    }
    Ok(())
}

#[test]
fn states_study_tiny() -> Result<()> {
    run_tiny("states")
}

#[test]
fn reward_change_study_tiny() -> Result<()> {
    run_tiny("reward-change")
}

#[test]
fn model_reuse_study_tiny() -> Result<()> {
    run_tiny("model-reuse")
}

#[test]
fn planners_study_tiny() -> Result<()> {
    run_tiny("planners")
}

#[test]
fn uncertainty_matters_study_tiny() -> Result<()> {
    run_tiny("uncertainty-matters")
}

#[test]
fn material_study_tiny() -> Result<()> {
    run_tiny("material")
}
