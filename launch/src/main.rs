fn main() -> anyhow::Result<()> {
    tasklevel_launch::run()
}
