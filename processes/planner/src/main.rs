fn main() -> anyhow::Result<()> {
    tasklevel_planner::run()
}
