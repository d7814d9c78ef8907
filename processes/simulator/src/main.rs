//! `simulator`: thin wrapper over `tasklevel_simulator::run`.

use clap::Parser;

fn main() -> anyhow::Result<()> {
    tasklevel_simulator::run(tasklevel_simulator::Cli::parse())
}
