//! Upgrades a format-2 stochastic NN file to the current format (the propagation mode and
//! error term that format 3 adds take the paper's defaults; the fold nets that format 4
//! adds are empty, as for every error-target mode but cross-validated), optionally
//! without optimiser state: how tests/data/study-checkpoints were made from a learning
//! run's checkpoints. The library itself refuses older formats.
//!
//!     cargo run --release -p tasklevel-models --example upgrade_v2 -- IN OUT [--without-optimizer-state]

use tasklevel_models::io::{HEADER_LEN, MAGIC};
use tasklevel_models::mlp::Mlp;
use tasklevel_models::nn::NnConfigV2;
use tasklevel_models::train::OptimizerState;
use tasklevel_models::{ErrorTerm, PropagationMode, StochasticNn};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn upgrade(bytes: &[u8]) -> Result<StochasticNn> {
    if bytes.len() < HEADER_LEN || bytes[..8] != MAGIC {
        return Err("not a tasklevel model file".into());
    }
    if u16::from_le_bytes([bytes[8], bytes[9]]) != 2 || bytes[10] != 1 {
        return Err("not a format-2 NN file".into());
    }
    let mut h = crc32fast::Hasher::new();
    h.update(&bytes[..28]);
    h.update(&bytes[HEADER_LEN..]);
    if h.finalize().to_le_bytes() != bytes[28..32] {
        return Err("checksum mismatch".into());
    }
    let payload = &bytes[HEADER_LEN..];
    let cfg = bincode::config::standard();
    let (_, used): (NnConfigV2, usize) = bincode::serde::decode_from_slice(payload, cfg)?;
    // Format 3 appends the two new config fields to the config.
    let mut v3 = payload[..used].to_vec();
    v3.extend(bincode::serde::encode_to_vec(
        (PropagationMode::default(), ErrorTerm::default()),
        cfg,
    )?);
    // Format 4 inserts the fold nets (and their optimiser states) after the prequential
    // residuals: find where those end.
    type UpToResiduals = (
        usize,
        usize,
        Mlp,
        Mlp,
        OptimizerState,
        OptimizerState,
        Vec<f64>,
        Vec<f64>,
        Vec<f64>,
    );
    let rest = &payload[used..];
    let (_, head): (UpToResiduals, usize) = bincode::serde::decode_from_slice(rest, cfg)?;
    v3.extend_from_slice(&rest[..head]);
    v3.extend(bincode::serde::encode_to_vec(
        (Vec::<Mlp>::new(), Vec::<OptimizerState>::new()),
        cfg,
    )?);
    v3.extend_from_slice(&rest[head..]);
    let (nn, used): (StochasticNn, usize) = bincode::serde::decode_from_slice(&v3, cfg)?;
    if used != v3.len() {
        return Err(format!("payload decodes from {used} of {} bytes", v3.len()).into());
    }
    // Through the library's own checks (and cache rebuild).
    Ok(StochasticNn::from_bytes(&nn.to_bytes()?)?)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(input), Some(output)) = (args.first(), args.get(1)) else {
        return Err("usage: upgrade_v2 IN OUT [--without-optimizer-state]".into());
    };
    let nn = upgrade(&std::fs::read(input)?)?;
    let bytes = if args.iter().any(|a| a == "--without-optimizer-state") {
        nn.to_bytes_without_optimizer_state()?
    } else {
        nn.to_bytes()?
    };
    std::fs::write(output, &bytes)?;
    println!("{input} → {output}: {} bytes", bytes.len());
    Ok(())
}
