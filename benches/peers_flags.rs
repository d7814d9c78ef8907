//! The `--peers [--reps N]` flags of the bench binaries `benches/peers.sh` runs. Each
//! bench includes this file (`#[path]`), so the flags mean the same in every crate.

/// The repetitions to time when the bench was started with `--peers` (`--reps N`, at
/// least 1; `default` without it), `None` without `--peers`.
pub fn peers_reps(default: usize) -> Option<usize> {
    let args: Vec<String> = std::env::args().collect();
    if !args.iter().any(|a| a == "--peers") {
        return None;
    }
    let reps = args
        .iter()
        .position(|a| a == "--reps")
        .and_then(|i| args.get(i + 1))
        .map(|r| r.parse().expect("--reps takes a positive integer"))
        .unwrap_or(default);
    Some(reps.max(1))
}
