//! `learner`: thin wrapper over `tasklevel_learner::run`.

use clap::Parser;

fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_learner::run(tasklevel_learner::Cli::parse()))
}
