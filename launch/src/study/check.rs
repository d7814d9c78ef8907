//! Checks a launch file's process tables with each process's own config rules, so a
//! misspelt key fails the study before any run starts, not every run at start-up.

use crate::config::LaunchFile;
use anyhow::{Context, Result};

/// Parses and validates every process table of `launch` (with the run-level keys filled
/// in) as the process itself would; `what` names the config in errors.
pub fn process_tables(launch: &LaunchFile, what: &str) -> Result<()> {
    for (name, table) in launch.process_tables() {
        let text = toml::to_string(&table).with_context(|| format!("{what}: [{name}]"))?;
        let checked: Result<()> = match name.as_str() {
            "simulator" => tasklevel_simulator::SimConfig::from_toml(&text)
                .map(drop)
                .map_err(Into::into),
            "learner" => tasklevel_learner::LearnerConfig::parse(&text, "[learner]")
                .and_then(|c| c.validate())
                .map_err(Into::into),
            "planner" => toml::from_str::<tasklevel_planner::config::PlannerConfig>(&text)
                .map_err(anyhow::Error::from)
                .and_then(|c| c.validate()),
            // The bridge reads no config yet.
            _ => Ok(()),
        };
        checked.with_context(|| format!("{what}: in [{name}]"))?;
    }
    Ok(())
}
