//! The learner process (not yet implemented; see the issues).

/// Runs the learner process.
pub fn run() -> anyhow::Result<()> {
    anyhow::bail!("the learner process is not implemented yet")
}
