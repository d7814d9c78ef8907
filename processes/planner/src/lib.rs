//! The planner process (not yet implemented; see the issues).

/// Runs the planner process.
pub fn run() -> anyhow::Result<()> {
    anyhow::bail!("the planner process is not implemented yet")
}
