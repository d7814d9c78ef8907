//! `tunnel`: thin wrapper over `tasklevel_tunnel::main`.

use clap::Parser;

fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_tunnel::main(tasklevel_tunnel::Cli::parse()))
}
