//! `learner`: thin wrapper over `tasklevel_learner::main`.

use clap::Parser;

fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_learner::main(tasklevel_learner::Cli::parse()))
}
