fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_bridge::main_with_args())
}
