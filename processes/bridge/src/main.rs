fn main() -> anyhow::Result<()> {
    tasklevel_bridge::main_with_args()
}
