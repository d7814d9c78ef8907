//! `simulator`: thin wrapper over `tasklevel_simulator::run`.

use clap::Parser;

fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_simulator::run(tasklevel_simulator::Cli::parse()))
}
