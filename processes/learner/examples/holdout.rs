//! How well a stage's model generalises to contexts it never saw: trains the stage's
//! model of the learner config on the first episodes of a run's transition log (online,
//! one retrain per sample, as the learner does) and prints the RMSE per output on the
//! later episodes, beside the spread of those outputs (the RMSE of predicting their
//! mean). For choosing model settings on a recorded run without planning.
//!
//! `cargo run --release -p tasklevel-learner --example holdout -- RUN_DIR STAGE TRAIN
//! [LEARNER_TOML]` (TRAIN: episodes to train on; the rest are held out).

use anyhow::{Context, Result, bail};
use std::path::Path;
use tasklevel_learner::LearnerConfig;
use tasklevel_learner::stage::{learn, model_dims, new_model};
use tasklevel_learner::transitions_log;
use tasklevel_learner::transitions_log::LogRecord;
use tasklevel_process::ProcessConfig;
use tasklevel_task::{ActionBounds, chain_spec};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [run_dir, stage, train, rest @ ..] = args.as_slice() else {
        bail!("usage: holdout RUN_DIR STAGE TRAIN [LEARNER_TOML]");
    };
    let run_dir = Path::new(run_dir);
    let n: usize = stage.parse().context("STAGE")?;
    let train: u64 = train.parse().context("TRAIN")?;
    let config = match rest.first() {
        Some(p) => LearnerConfig::load(Path::new(p))?,
        None => LearnerConfig::load(&run_dir.join("learner.toml"))?,
    };
    let spec = chain_spec(config.feature_set, &ActionBounds::default());
    let records = transitions_log::read(&run_dir.join(transitions_log::LOG_FILE))?.records;
    let mine: Vec<_> = records.iter().filter(|r| r.stage as usize == n).collect();
    let (fit, held): (Vec<&LogRecord>, Vec<&LogRecord>) =
        mine.into_iter().partition(|r| r.episode < train);
    let (i, o) = model_dims(&spec, n);
    // HOLDOUT_INPUTS=2,6: only those inputs vary (the others are set to 0, and a model
    // ignores an input that never varied), to see what the others cost.
    let keep: Option<Vec<usize>> = std::env::var("HOLDOUT_INPUTS")
        .ok()
        .map(|v| v.split(',').filter_map(|x| x.trim().parse().ok()).collect());
    let masked = |r: &LogRecord| -> LogRecord {
        let mut r = r.clone();
        if let Some(k) = &keep {
            let ns = r.state.len();
            for (j, v) in r.state.iter_mut().enumerate() {
                if !k.contains(&j) {
                    *v = 0.0;
                }
            }
            for (j, v) in r.action.iter_mut().enumerate() {
                if !k.contains(&(ns + j)) {
                    *v = 0.0;
                }
            }
        }
        r
    };
    let fit: Vec<LogRecord> = fit.into_iter().map(masked).collect();
    let held: Vec<LogRecord> = held.into_iter().map(masked).collect();
    let mut model = new_model(&config, n, i, o)?;
    for r in &fit {
        learn(&mut model, &spec.stages[n], &[r])?;
    }
    let names = config.feature_set.feature_names(n + 1)?;
    let learned = &spec.stages[n].learned;
    let mut sq = vec![0.0; o];
    let mut ys: Vec<Vec<f64>> = vec![Vec::new(); o];
    for r in &held {
        let (mean, _) = model.as_model().predict_one(&r.input(), None)?;
        for (j, y) in r.target(&spec.stages[n]).iter().enumerate() {
            sq[j] += (y - mean[j]).powi(2);
            ys[j].push(*y);
        }
    }
    println!(
        "stage {n} ({}), trained on {} samples, held out {}:",
        spec.stages[n].name,
        fit.len(),
        held.len()
    );
    for j in 0..o {
        let k = ys[j].len().max(1) as f64;
        let m = ys[j].iter().sum::<f64>() / k;
        let sd = (ys[j].iter().map(|y| (y - m).powi(2)).sum::<f64>() / k).sqrt();
        println!(
            "  {:<18} rmse {:.4}  spread {:.4}",
            names[learned[j]],
            (sq[j] / k).sqrt(),
            sd
        );
    }
    Ok(())
}
