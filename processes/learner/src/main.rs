//! `learner`: thin wrapper over `tasklevel_learner::run`.

use clap::Parser;

fn main() -> anyhow::Result<()> {
    tasklevel_learner::run(tasklevel_learner::Cli::parse())
}
