//! `simulator`: thin wrapper over `tasklevel_simulator::main`.

use clap::Parser;

fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_simulator::main(tasklevel_simulator::Cli::parse()))
}
