fn main() -> anyhow::Result<()> {
    tasklevel_bridge::run()
}
