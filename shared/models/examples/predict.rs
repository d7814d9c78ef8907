//! What one stage model predicts at given inputs: loads a model file and, for each input
//! row on stdin (comma-separated, state then action), prints the predicted mean and
//! standard deviation per output, deterministic input and with every input given the
//! standard deviation `--input-sd` (one value or one per input dimension). For looking
//! at where a chain's uncertainty comes from.
//!
//!     echo "0,0,0.01,-0.02,0.05,0.6" | cargo run --release -p tasklevel-models --example predict -- MODEL [--input-sd SD]

use nalgebra::DMatrix;
use std::io::BufRead;
use tasklevel_models::{AnyModel, BatchCov, GaussianBatch, StochasticModel};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn parse_list(s: &str) -> Result<Vec<f64>> {
    Ok(s.split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()?)
}

fn show(label: &str, p: &tasklevel_models::PredictionBatch) {
    let sd: Vec<String> = (0..p.mean.nrows())
        .map(|i| {
            format!(
                "{:+.4}±{:.4}",
                p.mean[(i, 0)],
                p.cov[0][(i, i)].max(0.0).sqrt()
            )
        })
        .collect();
    println!("  {label}: {}", sd.join("  "));
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(path) = args.first() else {
        return Err("usage: predict MODEL [--input-sd SD[,SD…]] < rows".into());
    };
    let input_sd = match args.iter().position(|a| a == "--input-sd") {
        Some(i) => parse_list(args.get(i + 1).ok_or("--input-sd needs a value")?)?,
        None => vec![],
    };
    let model: Box<dyn StochasticModel> = match AnyModel::from_bytes(&std::fs::read(path)?)? {
        AnyModel::Nn(m) => m,
        AnyModel::Lwr(m) => Box::new(m),
    };
    let d = model.input_dim();
    for line in std::io::stdin().lock().lines() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let x = parse_list(&line)?;
        if x.len() != d {
            return Err(format!("row has {} values, the model takes {d}", x.len()).into());
        }
        println!("x = {x:?}");
        let mean = DMatrix::from_column_slice(d, 1, &x);
        show(
            "deterministic",
            &model.predict(&GaussianBatch::deterministic(mean.clone()))?,
        );
        if !input_sd.is_empty() {
            let sd = |i: usize| input_sd[if input_sd.len() == 1 { 0 } else { i }];
            let cov = DMatrix::from_fn(d, d, |i, j| if i == j { sd(i) * sd(i) } else { 0.0 });
            let batch = GaussianBatch {
                mean,
                cov: BatchCov::Full(vec![cov]),
            };
            show("with input sd", &model.predict(&batch)?);
        }
    }
    Ok(())
}
