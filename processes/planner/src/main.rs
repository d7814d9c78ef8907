//! `planner`: thin wrapper over `tasklevel_planner::main`.

use clap::Parser;

fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_planner::main(tasklevel_planner::Cli::parse()))
}
