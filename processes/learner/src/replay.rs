//! Offline replay (`learner --replay RUN_DIR`): rebuilds every stage's model from a run's
//! transition log, in log order and with the configured settings (no bus, no other
//! process), and reports per stage the prequential error — each sample predicted by the
//! model trained on the samples before it, from the 4th sample on — its calibration (the
//! fraction of outputs within ±1σ and ±2σ of that prediction) and the final training
//! error, per output dimension and overall. Writes `replay.txt` and the models.

use crate::config::LearnerConfig;
use crate::stage::{
    DimError, check_dims, checkpoint_path, learn, model_dims, new_model, write_atomic,
};
use crate::transitions_log::{self, LOG_FILE, LogError, LogRecord};
use nalgebra::DMatrix;
use std::fmt::Write as _;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tasklevel_models::{Coverage, GaussianBatch, ModelError, TrainReport};
use tasklevel_process::ProcessConfig;

/// Prequential errors are counted from this many samples before the predicted one on.
pub const PREQUENTIAL_FROM: usize = 3;

/// What a replay does beyond the log and the config.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayOptions {
    /// Replay only the transitions of the first N episodes.
    pub episodes: Option<u64>,
    /// Score the prequential predictions from each stage's K-th sample on (counted from
    /// 1; at least [`PREQUENTIAL_FROM`] + 1, the first a model can predict).
    pub score_from: usize,
    /// A progress bar on a terminal.
    pub progress: bool,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self {
            episodes: None,
            score_from: PREQUENTIAL_FROM + 1,
            progress: false,
        }
    }
}

/// Errors of a replay.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] crate::config::InvalidConfig),
    /// The log cannot be read.
    #[error(transparent)]
    Log(#[from] LogError),
    /// A record does not fit the configured chain.
    #[error(
        "record {index} of the log does not fit the configured chain ({why}); pass a \
         --config (or --feature-set) matching the run"
    )]
    Mismatch {
        /// 0-based index of the record among those replayed (after `--episodes`).
        index: usize,
        /// How it does not fit.
        why: DimError,
    },
    /// A model failed.
    #[error("stage {stage}: {source}")]
    Model {
        /// Stage index of the model.
        stage: usize,
        /// What the model reported.
        #[source]
        source: ModelError,
    },
    /// Writing results failed.
    #[error("writing {path}: {source}")]
    Write {
        /// The file or directory being written.
        path: String,
        /// Why writing failed.
        #[source]
        source: std::io::Error,
    },
}

/// Replay results of one stage.
#[derive(Debug, Clone)]
pub struct StageReplay {
    /// Stage index.
    pub stage: usize,
    /// Stage name (from the chain spec).
    pub name: String,
    /// Names of the output dimensions (x_{n+1}).
    pub outputs: Vec<String>,
    /// Samples of the stage replayed (= retrains).
    pub samples: usize,
    /// Samples predicted prequentially.
    pub evaluated: usize,
    /// Prequential predictions that failed (numerical errors), not in the errors.
    pub failed_predictions: usize,
    /// Prequential RMSE per output dimension.
    pub preq_rmse: Vec<f64>,
    /// Prequential RMSE over all output dimensions.
    pub preq_rmse_all: f64,
    /// Root mean predicted variance (the model's own error estimate) over the same
    /// predictions, all output dimensions.
    pub preq_pred_sd: f64,
    /// How often the observed output fell within ±1σ / ±2σ of those predictions.
    pub preq_coverage: Coverage,
    /// Final model's RMSE on its own training samples, per output dimension (NaN when
    /// there are none or the model cannot predict).
    pub train_rmse: Vec<f64>,
    /// The same over all output dimensions.
    pub train_rmse_all: f64,
    /// The last retrain's report.
    pub last_report: TrainReport,
    /// Retrains done.
    pub retrains: usize,
    /// Wall time of all retrains.
    pub train_time: Duration,
    /// Mini-batch updates of all retrains (both nets).
    pub updates: usize,
    /// Whether the final model is bit-identical to the run's checkpoint (None: none).
    pub same_as_checkpoint: Option<bool>,
}

/// Replay results.
#[derive(Debug, Clone)]
pub struct ReplayReport {
    /// The transition log read.
    pub log: PathBuf,
    /// Transitions replayed (after the `--episodes` limit).
    pub records: usize,
    /// Distinct episodes among them.
    pub episodes: usize,
    /// One line: feature set and model settings used.
    pub settings: String,
    /// Results per stage, in stage order.
    pub stages: Vec<StageReplay>,
    /// Where the rebuilt models were written (`stage-<n>.model`).
    pub models_dir: PathBuf,
    /// A torn tail that was ignored (the file is not changed by a replay).
    pub ignored_tail: Option<transitions_log::Tail>,
    /// The prequential predictions were scored from each stage's sample this on.
    pub score_from: usize,
}

fn rmse(sum_sq: f64, n: usize) -> f64 {
    if n == 0 {
        f64::NAN
    } else {
        (sum_sq / n as f64).sqrt()
    }
}

fn fmt_num(x: f64) -> String {
    if x.is_nan() {
        "-".into()
    } else {
        format!("{x:.3e}")
    }
}

impl ReplayReport {
    /// The report as text (printed and written to `replay.txt`).
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "replay of {}: {} transitions, {} episodes",
            self.log.display(),
            self.records,
            self.episodes
        );
        let _ = writeln!(s, "settings: {}", self.settings);
        if let Some(t) = &self.ignored_tail {
            let _ = writeln!(
                s,
                "note: {} bytes of a torn record at offset {} were ignored ({})",
                t.len, t.offset, t.why
            );
        }
        let _ = writeln!(
            s,
            "prequential error: each sample predicted by the model trained on the samples \
             before it (from sample {} of each stage on)",
            self.score_from
        );
        let _ = writeln!(s);
        let _ = writeln!(
            s,
            "{:<5} {:<16} {:>7} {:>9} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>11}  checkpoint",
            "stage",
            "name",
            "samples",
            "predicted",
            "preq_rmse",
            "pred_sd",
            "train_rmse",
            "mean_loss",
            "err_loss",
            "ms/retrain",
            "upd/retrain"
        );
        for r in &self.stages {
            let trained = r.last_report.trained;
            let per_retrain = |total: f64| {
                if r.retrains == 0 {
                    "-".to_string()
                } else {
                    format!("{:.1}", total / r.retrains as f64)
                }
            };
            let _ = writeln!(
                s,
                "{:<5} {:<16} {:>7} {:>9} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>11}  {}",
                r.stage,
                r.name,
                r.samples,
                r.evaluated,
                fmt_num(r.preq_rmse_all),
                fmt_num(r.preq_pred_sd),
                fmt_num(r.train_rmse_all),
                if trained && r.last_report.mean.updates > 0 {
                    fmt_num(r.last_report.mean.loss)
                } else {
                    "-".into()
                },
                if trained && r.last_report.error.updates > 0 {
                    fmt_num(r.last_report.error.loss)
                } else {
                    "-".into()
                },
                per_retrain(r.train_time.as_secs_f64() * 1e3),
                per_retrain(r.updates as f64),
                match r.same_as_checkpoint {
                    None => "none",
                    Some(true) => "identical",
                    Some(false) => "differs",
                }
            );
        }
        for r in self.stages.iter().filter(|r| r.failed_predictions > 0) {
            let _ = writeln!(
                s,
                "note: stage {}: {} prequential prediction(s) failed and are not counted",
                r.stage, r.failed_predictions
            );
        }
        let _ = writeln!(s);
        for (title, pick) in [
            (
                "prequential RMSE per output dimension",
                (|r: &StageReplay| &r.preq_rmse) as fn(&StageReplay) -> &Vec<f64>,
            ),
            ("final training RMSE per output dimension", |r| {
                &r.train_rmse
            }),
        ] {
            let _ = writeln!(s, "{title}:");
            for r in &self.stages {
                let parts: Vec<String> = r
                    .outputs
                    .iter()
                    .zip(pick(r))
                    .map(|(n, v)| format!("{n} {}", fmt_num(*v)))
                    .collect();
                let _ = writeln!(s, "  stage {} {:<16} {}", r.stage, r.name, parts.join("  "));
            }
        }
        self.calibration_table(&mut s);
        let _ = writeln!(s);
        let _ = writeln!(s, "models written to {}", self.models_dir.display());
        s
    }
}

impl ReplayReport {
    fn calibration_table(&self, s: &mut String) {
        let pct = |x: f64| {
            if x.is_nan() {
                "-".to_string()
            } else {
                format!("{:.0}%", 100.0 * x)
            }
        };
        let _ = writeln!(
            s,
            "calibration of the prequential prediction: outputs within ±1σ / ±2σ (a \
             Gaussian: 68% / 95%):"
        );
        for r in &self.stages {
            let c = &r.preq_coverage;
            let parts: Vec<String> = r
                .outputs
                .iter()
                .zip(c.within_1sd().into_iter().zip(c.within_2sd()))
                .map(|(n, (a, b))| format!("{n} {}/{}", pct(a), pct(b)))
                .collect();
            let _ = writeln!(
                s,
                "  stage {} {:<16} all {}/{}  {}",
                r.stage,
                r.name,
                pct(c.pooled_1sd()),
                pct(c.pooled_2sd()),
                parts.join("  ")
            );
        }
    }
}

impl ReplayReport {
    /// `calibration.csv`: per stage output, the prequential predictions scored and the
    /// fractions within ±1σ and ±2σ.
    pub fn calibration_csv(&self) -> String {
        let mut s = String::from("stage,name,output,count,within_1sd,within_2sd\n");
        for r in &self.stages {
            let c = &r.preq_coverage;
            for (n, (a, b)) in r
                .outputs
                .iter()
                .zip(c.within_1sd().into_iter().zip(c.within_2sd()))
            {
                let _ = writeln!(s, "{},{},{n},{},{a},{b}", r.stage, r.name, c.count());
            }
        }
        s
    }
}

/// Where a replay of `run_dir` writes: (`replay.txt` directory, models directory). With
/// `--out DIR`: DIR and DIR/models; without: the run directory and
/// RUN_DIR/replay-models (the run's own checkpoints are never overwritten).
pub fn out_paths(run_dir: &Path, out: Option<&Path>) -> (PathBuf, PathBuf) {
    match out {
        Some(o) => (o.to_path_buf(), o.join("models")),
        None => (run_dir.to_path_buf(), run_dir.join("replay-models")),
    }
}

/// Rebuilds the models of `run_dir`'s log with `config`; see the module doc.
pub fn replay(
    run_dir: &Path,
    out: Option<&Path>,
    config: &LearnerConfig,
    opts: ReplayOptions,
) -> Result<ReplayReport, ReplayError> {
    let ReplayOptions {
        episodes, progress, ..
    } = opts;
    let score_from = opts.score_from.max(PREQUENTIAL_FROM + 1);
    config.validate()?;
    let spec = config.spec();
    let log_path = run_dir.join(LOG_FILE);
    let parsed = transitions_log::read(&log_path)?;
    if let Some(t) = &parsed.tail {
        tracing::warn!(
            offset = t.offset,
            bytes = t.len,
            why = %t.why,
            "the log ends in a torn record; it is ignored (the file is not changed)"
        );
    }
    let mut records = parsed.records;
    if let Some(n) = episodes {
        records.retain(|r| r.episode < n);
    }
    for (index, r) in records.iter().enumerate() {
        check_dims(
            &spec,
            r.stage,
            r.state.len(),
            r.action.len(),
            r.next_state.len(),
        )
        .map_err(|why| ReplayError::Mismatch { index, why })?;
    }
    let n_stages = spec.stages.len();
    let mut models = Vec::with_capacity(n_stages);
    for n in 0..n_stages {
        let (i, o) = model_dims(&spec, n);
        models.push(new_model(config, n, i, o).map_err(|e| ReplayError::Model {
            stage: n,
            source: e,
        })?);
    }
    let mut reports: Vec<StageReplay> = (0..n_stages)
        .map(|n| StageReplay {
            stage: n,
            name: spec.stages[n].name.clone(),
            outputs: {
                let output = tasklevel_task::SubProcess::ALL[n].position() + 1;
                let names = config.feature_set.feature_names(output).unwrap_or_default();
                spec.stages[n]
                    .learned
                    .iter()
                    .map(|&j| names.get(j).cloned().unwrap_or_else(|| format!("y{j}")))
                    .collect()
            },
            samples: 0,
            evaluated: 0,
            failed_predictions: 0,
            preq_rmse: vec![0.0; spec.stages[n].learned.len()],
            preq_rmse_all: f64::NAN,
            preq_pred_sd: f64::NAN,
            preq_coverage: Coverage::new(spec.stages[n].learned.len()),
            train_rmse: vec![f64::NAN; spec.stages[n].learned.len()],
            train_rmse_all: f64::NAN,
            last_report: TrainReport::default(),
            retrains: 0,
            train_time: Duration::ZERO,
            updates: 0,
            same_as_checkpoint: None,
        })
        .collect();
    let mut pred_var = vec![0.0; n_stages];
    let bar = (progress && std::io::stderr().is_terminal()).then(|| {
        let b = indicatif::ProgressBar::new(records.len() as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "replay {bar:40.cyan/blue} {pos}/{len} transitions [{elapsed_precise}, eta {eta}]",
        ) {
            b.set_style(style);
        }
        b
    });
    for r in &records {
        let n = r.stage as usize;
        let (model, rep) = (&mut models[n], &mut reports[n]);
        let x = r.input();
        let y = r.target(&spec.stages[n]);
        if model.num_samples() + 1 >= score_from && model.as_model().is_predictable() {
            match model.as_model().predict_one(&x, None) {
                Ok((mean, cov)) => {
                    rep.preq_coverage
                        .add(&mean, &cov, &y)
                        .map_err(|e| ReplayError::Model {
                            stage: n,
                            source: e,
                        })?;
                    for (j, y) in y.iter().enumerate() {
                        let e = y - mean[j];
                        rep.preq_rmse[j] += e * e;
                        pred_var[n] += cov[(j, j)].max(0.0);
                    }
                    rep.evaluated += 1;
                }
                Err(e) => {
                    if rep.failed_predictions == 0 {
                        tracing::warn!(stage = n, seq = r.seq, error = %e, "prediction failed; counted and skipped");
                    }
                    rep.failed_predictions += 1;
                }
            }
        }
        let start = Instant::now();
        rep.last_report = learn(model, &spec.stages[n], &[r]).map_err(|e| ReplayError::Model {
            stage: n,
            source: e,
        })?;
        rep.train_time += start.elapsed();
        rep.updates += rep.last_report.mean.updates + rep.last_report.error.updates;
        rep.retrains += 1;
        rep.samples += 1;
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let (_, models_dir) = out_paths(run_dir, out);
    std::fs::create_dir_all(&models_dir).map_err(|e| ReplayError::Write {
        path: models_dir.display().to_string(),
        source: e,
    })?;
    for (n, (model, rep)) in models.iter().zip(reports.iter_mut()).enumerate() {
        let d = rep.preq_rmse.len();
        let total: f64 = rep.preq_rmse.iter().sum();
        rep.preq_rmse_all = rmse(total, rep.evaluated * d);
        rep.preq_pred_sd = rmse(pred_var[n], rep.evaluated * d);
        for v in &mut rep.preq_rmse {
            *v = rmse(*v, rep.evaluated);
        }
        let mine: Vec<&LogRecord> = records.iter().filter(|r| r.stage as usize == n).collect();
        if !mine.is_empty() && model.as_model().is_predictable() {
            let (i, _) = model_dims(&spec, n);
            let xs: Vec<f64> = mine.iter().flat_map(|r| r.input()).collect();
            let batch =
                GaussianBatch::deterministic(DMatrix::from_column_slice(i, mine.len(), &xs));
            let p = model
                .as_model()
                .predict(&batch)
                .map_err(|e| ReplayError::Model {
                    stage: n,
                    source: e,
                })?;
            let mut per = vec![0.0; d];
            for (c, r) in mine.iter().enumerate() {
                for (j, y) in r.target(&spec.stages[n]).iter().enumerate() {
                    per[j] += (y - p.mean[(j, c)]).powi(2);
                }
            }
            rep.train_rmse_all = rmse(per.iter().sum(), mine.len() * d);
            rep.train_rmse = per.iter().map(|s| rmse(*s, mine.len())).collect();
        }
        let bytes = model.to_bytes().map_err(|e| ReplayError::Model {
            stage: n,
            source: e,
        })?;
        let ckpt = checkpoint_path(&run_dir.join("models"), n);
        rep.same_as_checkpoint = std::fs::read(&ckpt).ok().map(|b| b == bytes);
        let path = checkpoint_path(&models_dir, n);
        write_atomic(&path, &bytes).map_err(|e| ReplayError::Write {
            path: path.display().to_string(),
            source: e,
        })?;
    }
    let episodes: std::collections::BTreeSet<u64> = records.iter().map(|r| r.episode).collect();
    Ok(ReplayReport {
        log: log_path,
        records: records.len(),
        episodes: episodes.len(),
        settings: format!(
            "feature set {}, model {}",
            config.feature_set,
            config.describe_model()
        ),
        stages: reports,
        models_dir,
        ignored_tail: parsed.tail,
        score_from,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::Learner;
    use crate::synthetic;
    use crate::transitions_log::tests::Scratch;
    use tasklevel_models::ErrorTargets;

    #[test]
    fn replay_rebuilds_the_live_models_bit_for_bit_and_reports_errors() {
        let s = Scratch::new("replay");
        let cfg = LearnerConfig {
            hidden: Some(vec![6]),
            max_updates: Some(40),
            ..LearnerConfig::default()
        };
        let (mut l, _) = Learner::open(&s.0, cfg.clone()).expect("open");
        let spec = l.spec().clone();
        for seq in 0..24 {
            l.ingest(&synthetic::transition(&spec, 1, seq)).expect("i");
            l.commit().expect("c");
            while l.train_next().expect("t").is_some() {}
        }
        drop(l);
        let out = s.0.join("out");
        let rep = replay(&s.0, Some(&out), &cfg, ReplayOptions::default()).expect("replay");
        assert_eq!(rep.records, 24);
        assert_eq!(rep.episodes, 6);
        for r in &rep.stages {
            assert_eq!(r.samples, 6);
            assert_eq!(r.evaluated, 3);
            assert_eq!(r.same_as_checkpoint, Some(true), "stage {}", r.stage);
            assert!(r.preq_rmse_all.is_finite() && r.preq_rmse_all >= 0.0);
            assert!(r.train_rmse_all.is_finite());
            assert_eq!(r.preq_rmse.len(), spec.stages[r.stage].learned.len());
            assert!(
                out.join(format!("models/stage-{}.model", r.stage))
                    .is_file()
            );
        }
        let table = rep.table();
        assert!(
            table.contains("preq_rmse") && table.contains("identical"),
            "{table}"
        );
        // the models as they were after the first 4 episodes: 4 samples per stage, and
        // no longer the final checkpoints
        let early = replay(
            &s.0,
            Some(&s.0.join("early")),
            &cfg,
            ReplayOptions {
                episodes: Some(4),
                ..ReplayOptions::default()
            },
        )
        .expect("replay 4");
        for r in &early.stages {
            assert_eq!(r.samples, 4, "stage {}", r.stage);
            assert_eq!(r.same_as_checkpoint, Some(false), "stage {}", r.stage);
        }
        // another model kind on the same log: differs from the checkpoints
        let lwr = LearnerConfig {
            model: crate::config::ModelChoice::Lwr,
            ..cfg
        };
        let rep = replay(&s.0, None, &lwr, ReplayOptions::default()).expect("replay lwr");
        assert!(
            rep.stages
                .iter()
                .all(|r| r.same_as_checkpoint == Some(false))
        );
        assert!(s.0.join("replay-models/stage-0.model").is_file());
    }

    /// A real 30-episode pouring run (tests/data/README.md): relearnt with the paper's
    /// in-sample error targets and with prequential ones, the calibration of the
    /// prequential predictions per stage.
    #[test]
    fn prequential_error_targets_are_calibrated_on_a_recorded_run() {
        let run = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pour-30-episodes");
        let s = Scratch::new("replay-calibration");
        let mut pooled = Vec::new();
        for mode in [ErrorTargets::InSample, ErrorTargets::Prequential] {
            let cfg = LearnerConfig {
                error_targets: mode,
                ..LearnerConfig::default()
            };
            let rep = replay(
                &run,
                Some(&s.0.join(mode.name())),
                &cfg,
                ReplayOptions::default(),
            )
            .expect("replay");
            assert_eq!((rep.records, rep.episodes), (120, 30));
            let table = rep.table();
            println!("error targets {mode}:");
            for line in table
                .lines()
                .skip_while(|l| !l.starts_with("calibration"))
                .take(5)
            {
                println!("  {line}");
            }
            for r in &rep.stages {
                assert_eq!(r.preq_coverage.count(), 27, "stage {}", r.stage);
                assert_eq!(r.preq_coverage.dim(), r.outputs.len());
            }
            let stage_cov: Vec<(f64, f64)> = rep
                .stages
                .iter()
                .map(|r| (r.preq_coverage.pooled_1sd(), r.preq_coverage.pooled_2sd()))
                .collect();
            pooled.push((mode, stage_cov));
        }
        let (_, paper) = &pooled[0];
        let (_, preq) = &pooled[1];
        for (n, (&(p1, _), &(q1, q2))) in paper.iter().zip(preq).enumerate() {
            // the paper's interpolating nets are confident where they are wrong: far
            // below the 68 % of a calibrated model (15–41 % on this run)
            assert!(p1 < 0.5, "stage {n}: in-sample ±1σ coverage {p1}");
            assert!(
                (0.45..=0.95).contains(&q1),
                "stage {n}: prequential ±1σ {q1}"
            );
            assert!(
                (0.65..=1.0).contains(&q2) && q2 >= q1,
                "stage {n}: prequential ±2σ {q2}"
            );
        }
        let mean_1sd = preq.iter().map(|c| c.0).sum::<f64>() / preq.len() as f64;
        assert!(
            (0.55..=0.85).contains(&mean_1sd),
            "mean ±1σ over stages {mean_1sd}"
        );
    }
}
