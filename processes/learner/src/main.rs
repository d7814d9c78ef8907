fn main() -> anyhow::Result<()> {
    tasklevel_learner::run()
}
