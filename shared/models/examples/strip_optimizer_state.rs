//! Writes a stochastic NN checkpoint without its optimisers' state (the samples, weights
//! and standardisation stay): a 3×200 Adam checkpoint shrinks from ~4 MB to a third, for
//! test fixtures. The next training of the stripped model starts its optimisers afresh.
//!
//! `cargo run --release -p tasklevel-models --example strip_optimizer_state -- IN OUT`

use tasklevel_models::StochasticNn;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [input, output] = args.as_slice() else {
        return Err("usage: strip_optimizer_state IN OUT".into());
    };
    let nn = StochasticNn::load(std::path::Path::new(input))?;
    let bytes = nn.to_bytes_without_optimizer_state()?;
    tasklevel_models::io::write_file(std::path::Path::new(output), &bytes)?;
    println!("{output}: {} bytes", bytes.len());
    Ok(())
}
