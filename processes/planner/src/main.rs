fn main() -> anyhow::Result<()> {
    tasklevel_planner::main_with_args()
}
