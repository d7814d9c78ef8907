fn main() -> std::process::ExitCode {
    tasklevel_process::exit_code(tasklevel_planner::main_with_args())
}
