//! Learner figures (medians): retrain time of one new sample at 10 and 50 samples per
//! model kind/preset and error-target mode, model file size, checkpoint write, and
//! store+fsync of a transition.
//! `cargo bench -p tasklevel-learner --bench retrain [-- quick]` (quick: fast, online and
//! lwr only).

#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};
use tasklevel_learner::config::{LearnerConfig, ModelChoice, NnPreset};
use tasklevel_learner::learner::Learner;
use tasklevel_learner::stage::{learn, model_dims, new_model, write_atomic};
use tasklevel_learner::synthetic;
use tasklevel_learner::transitions_log::LogRecord;
use tasklevel_models::ErrorTargets;
use tasklevel_task::{ActionBounds, FeatureSet, chain_spec};

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn ms(d: Duration) -> String {
    format!("{:.3} ms", d.as_secs_f64() * 1e3)
}

fn main() {
    let quick = std::env::args().any(|a| a == "quick");
    let spec = chain_spec(FeatureSet::Compact, &ActionBounds::default());
    let stage = 1; // move_to_pour: 5 state + 2 action → 5
    let (i, o) = model_dims(&spec, stage);
    let records: Vec<LogRecord> = (0..60)
        .map(|e| LogRecord::from_transition(&synthetic::transition(&spec, 1, 4 * e + stage as u64)))
        .collect();
    let (paper, preq) = (ErrorTargets::InSample, ErrorTargets::Prequential);
    let mut cases = vec![
        ("nn fast in_sample", ModelChoice::Nn, NnPreset::Fast, paper),
        ("nn fast prequential", ModelChoice::Nn, NnPreset::Fast, preq),
        (
            "nn online in_sample",
            ModelChoice::Nn,
            NnPreset::Online,
            paper,
        ),
        (
            "nn online prequential",
            ModelChoice::Nn,
            NnPreset::Online,
            preq,
        ),
        ("lwr", ModelChoice::Lwr, NnPreset::Fast, paper),
    ];
    if !quick {
        cases.push(("nn adam in_sample", ModelChoice::Nn, NnPreset::Adam, paper));
        cases.push((
            "nn paper in_sample",
            ModelChoice::Nn,
            NnPreset::Paper,
            paper,
        ));
    }
    println!("stage {stage} model {i} -> {o}, synthetic samples");
    println!(
        "{:<28} {:>7} {:>14} {:>9} {:>9} {:>11} {:>15}",
        "model", "samples", "retrain", "updates", "converged", "model size", "checkpoint"
    );
    let dir = std::env::temp_dir().join(format!("tl-learner-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (name, kind, preset, error_targets) in cases {
        let config = LearnerConfig {
            model: kind,
            nn_preset: preset,
            error_targets,
            ..LearnerConfig::default()
        };
        for n in [10usize, 50] {
            // Warm model: the paper protocol up to n-1 samples would take long with the
            // big presets; train once on n-1 (warm start), then time the n-th retrain.
            let mut warm = new_model(&config, stage, i, o).unwrap();
            let first: Vec<&LogRecord> = records[..n - 1].iter().collect();
            learn(&mut warm, &spec.stages[stage], &first).unwrap();
            let reps = if preset == NnPreset::Fast || kind == ModelChoice::Lwr {
                9
            } else {
                3
            };
            let mut times = Vec::new();
            let mut report = None;
            for _ in 0..reps {
                let mut m = warm.clone();
                let t = Instant::now();
                report = Some(learn(&mut m, &spec.stages[stage], &[&records[n - 1]]).unwrap());
                times.push(t.elapsed());
            }
            let bytes = warm.to_bytes().unwrap();
            let path = dir.join("stage.model");
            let ck: Vec<Duration> = (0..5)
                .map(|_| {
                    let t = Instant::now();
                    write_atomic(&path, &bytes).unwrap();
                    t.elapsed()
                })
                .collect();
            let r = report.unwrap();
            println!(
                "{:<28} {:>7} {:>14} {:>9} {:>9} {:>8.1} kB {:>15}",
                name,
                n,
                ms(median(times)),
                r.mean.updates + r.error.updates,
                r.mean.converged && r.error.converged,
                bytes.len() as f64 / 1024.0,
                ms(median(ck)),
            );
        }
    }
    // Store + fsync of one transition (what an ack waits for).
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    let (mut l, _) = Learner::open(&run, LearnerConfig::default()).unwrap();
    let mut times = Vec::new();
    for seq in 0..200 {
        let t = synthetic::transition(&spec, 1, seq);
        let start = Instant::now();
        l.ingest(&t).unwrap();
        l.commit().unwrap();
        times.push(start.elapsed());
    }
    println!(
        "store + fsync of one transition: median {}",
        ms(median(times))
    );
    drop(l);
    let _ = std::fs::remove_dir_all(&dir);
}
