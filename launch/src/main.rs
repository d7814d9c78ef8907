fn main() -> anyhow::Result<()> {
    tasklevel_launch::main_with_args()
}
