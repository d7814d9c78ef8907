//! The launcher (not yet implemented; see the issues).

/// Runs a launch file.
pub fn run() -> anyhow::Result<()> {
    anyhow::bail!("the launcher is not implemented yet")
}
