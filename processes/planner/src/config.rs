//! The planner's configuration file (TOML). Every key is optional; defaults below.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Planner settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// Run seed (the launcher sets it). Default 1. Each plan's random starts and
    /// exploration come from the request's own seed, which the simulator derives from it.
    pub seed: u64,
    /// "compact" (2,3,5,4,2) or "redundant" (12,13,16,4,2). Default "compact".
    pub feature_set: String,
    /// Wait for models trained on every sample the requester sent (reproducible, the
    /// paper's protocol). Default true. A request can also ask for it with its flag.
    pub lock_step: bool,
    /// Longest lock-step wait for models, milliseconds; then the planner answers with
    /// what it has and flags the answer as timed out. Default 120000.
    pub lock_step_timeout_ms: u64,
    /// A stage is plannable once its model holds at least this many samples; until then
    /// actions are random in bounds (exploratory). Default 3 (the paper).
    pub min_samples: u64,
    /// Uniform random starting points per plan. Default 16.
    pub random_starts: usize,
    /// Candidates screened (one forward batch) to pick the random starts. Default 128.
    pub screening: usize,
    /// Iteration cap of DDP. Default 100.
    pub max_iterations: usize,
    /// Best past episodes whose actions are added as starting points. Default 4.
    pub past_starts: usize,
    /// κ: weight of the summed reward standard deviations (> 0 optimistic). Default 0.
    pub kappa: f64,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            feature_set: "compact".into(),
            lock_step: true,
            lock_step_timeout_ms: 120_000,
            min_samples: 3,
            random_starts: 16,
            screening: 128,
            max_iterations: 100,
            past_starts: 4,
            kappa: 0.0,
        }
    }
}

impl PlannerConfig {
    /// Reads `path`; unknown keys and bad values are errors naming the key.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("reading planner config {}: {e}", path.display()))?;
        let c: Self = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("planner config {}: {e}", path.display()))?;
        c.validate()?;
        Ok(c)
    }

    /// Checks values.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.feature_set
            .parse::<tasklevel_task::FeatureSet>()
            .map_err(|e| anyhow::anyhow!("planner config feature_set: {e}"))?;
        if !self.kappa.is_finite() {
            anyhow::bail!("planner config kappa must be finite");
        }
        if self.max_iterations == 0 {
            anyhow::bail!("planner config max_iterations must be at least 1");
        }
        Ok(())
    }
}
