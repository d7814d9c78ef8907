//! `bridge`: thin wrapper over `tasklevel_bridge::main`.

use clap::Parser;

fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_bridge::main(tasklevel_bridge::Cli::parse()))
}
