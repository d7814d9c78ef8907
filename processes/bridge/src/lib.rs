//! The bridge process (not yet implemented; see the issues).

/// Runs the bridge process.
pub fn run() -> anyhow::Result<()> {
    anyhow::bail!("the bridge process is not implemented yet")
}
