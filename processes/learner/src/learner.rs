//! The learner's state without the bus: the transition log, the ack tracker and one model
//! per stage, with the start-up reconciliation of log and checkpoints.
//!
//! The flow per transition is [`Learner::ingest`] (check, classify, append, mark
//! stored), [`Learner::commit`] (fsync; only then may the ack go out) and later
//! [`Learner::train_next`] (add to the stage's model, retrain, serialise, checkpoint).
//! Training is kept apart from storing so that acks never wait for training.

use crate::config::LearnerConfig;
use crate::coverage::Coverage;
use crate::rejections::{Rejection, RejectionJournal};
use crate::stage::{
    CheckpointUse, DimError, check_dims, checkpoint_path, judge_checkpoint, learn, model_dims,
    new_model, snapshot_dir_name, update_kind_code, write_atomic,
};
use crate::transitions_log::{LogError, LogRecord, Opened, TransitionLog};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tasklevel_bus::{AckTracker, Arrival};
use tasklevel_models::{AnyModel, ModelError, TrainReport};
use tasklevel_msgs::{Ack, Transition};
use tasklevel_process::ProcessConfig;
use tasklevel_task::{ChainSpec, SubProcess};

/// Errors of the learner core.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] crate::config::InvalidConfig),
    /// The transition log failed.
    #[error(transparent)]
    Log(#[from] LogError),
    /// A logged record does not fit the configured chain.
    #[error(
        "{path}: record {index} does not fit the configured chain ({why}); was the log \
         written with another feature set?"
    )]
    LogMismatch {
        /// The log file (the run's own or the prior data).
        path: String,
        /// 0-based index of the record in the file.
        index: usize,
        /// How it does not fit.
        why: DimError,
    },
    /// A model could not be built or encoded.
    #[error("stage {stage} model: {source}")]
    Model {
        /// Stage index of the model.
        stage: usize,
        /// What the model reported.
        #[source]
        source: ModelError,
    },
    /// The prior data (model reuse) could not be used.
    #[error("prior data {path}: {why}")]
    Prior {
        /// The prior transition log.
        path: String,
        /// Why it is unusable (e.g. it holds no transition of the chosen stages).
        why: String,
    },
    /// A directory could not be created.
    #[error("creating {path}: {source}")]
    Dir {
        /// The directory.
        path: String,
        /// Why creating it failed.
        #[source]
        source: std::io::Error,
    },
}

/// What [`Learner::ingest`] did with a transition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Ingest {
    /// Appended to the log (durable after the next commit) and queued for training.
    Stored(Arrival),
    /// Seen before: ignored.
    Duplicate,
    /// Does not fit the chain: not stored, recorded in the rejection journal, and
    /// acked as rejected (the sender drops it); a re-send of it is a duplicate.
    Rejected {
        /// How it does not fit.
        why: DimError,
    },
    /// Its source, episode and stage are stored already (under `stored_seq`): a re-run
    /// of an episode by a restarted sender. Not stored again; answered like a rejection.
    Repeated {
        /// Sequence number under which that stage of the episode was stored.
        stored_seq: u64,
    },
}

/// Counters since this learner was opened (not restored from the log).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Transitions appended to the log ([`Ingest::Stored`]).
    pub stored: u64,
    /// Of the stored ones, those that arrived ahead of a missing seq of their sender.
    pub gaps: u64,
    /// Re-sends of transitions already settled, ignored ([`Ingest::Duplicate`]).
    pub duplicates: u64,
    /// Transitions refused for not fitting the chain ([`Ingest::Rejected`]).
    pub rejected: u64,
    /// Transitions refused because their episode's stage was stored already
    /// ([`Ingest::Repeated`]).
    pub repeated: u64,
    /// Retrains that succeeded.
    pub retrains: u64,
    /// Retrains that failed (their model was not published).
    pub train_failures: u64,
    /// Checkpoint files written.
    pub checkpoints: u64,
    /// Stored samples of a reused stage that lie far outside the earlier run's data
    /// ([`crate::coverage`]): its model predicted them by extrapolation.
    pub outside_prior: u64,
}

/// A finished retrain, ready to be published.
#[derive(Debug, Clone)]
pub struct Trained {
    /// Stage index of the model.
    pub stage: usize,
    /// Samples the model holds (the model-update version).
    pub version: u64,
    /// The training report of the retrain (of the last one, for
    /// [`Learner::current`]).
    pub report: TrainReport,
    /// The model file bytes (as checkpointed).
    pub bytes: Vec<u8>,
    /// The `MODEL_KIND_*` code of the model-update header.
    pub kind: u32,
    /// Model input and output dimensions: (`dim x_n + dim a_n`, `dim x_{n+1}`).
    pub dims: (usize, usize),
    /// Episode of the newest sample of this run (prior data does not count; 0 when there is none).
    pub episode: u64,
    /// Simulated time of the newest sample of this run, s.
    pub sim_time: f64,
    /// Wall time the retrain took (zero for [`Learner::current`]).
    pub train_time: Duration,
    /// True when the newest sample was the last stage of its episode.
    pub episode_done: bool,
}

#[derive(Debug)]
struct Stage {
    model: AnyModel,
    dims: (usize, usize),
    checkpoint: PathBuf,
    /// Checkpoint lags the model.
    stale: bool,
    retrains_since_checkpoint: u64,
    last_report: Option<TrainReport>,
    last_episode: u64,
    last_time: f64,
    /// Samples of an earlier run (`prior` in the config) that come before this run's
    /// own; model versions count this run's samples only.
    prior: usize,
}

impl Stage {
    /// Samples of this run in the model (its version); the prior ones not counted.
    fn own_samples(&self) -> usize {
        self.model.num_samples().saturating_sub(self.prior)
    }
}

/// The prior records (model reuse) of the configured stages, in their log's order;
/// empty without a `prior` key. The file is only read.
fn read_prior(config: &LearnerConfig, spec: &ChainSpec) -> Result<Vec<LogRecord>, LearnerError> {
    let Some(p) = &config.prior else {
        return Ok(Vec::new());
    };
    let path = p.log_file();
    let parsed = crate::transitions_log::read(&path)?;
    if let Some(tail) = &parsed.tail {
        tracing::warn!(
            file = %path.display(),
            bytes = tail.len,
            "prior data ends in a torn record; its complete records are used"
        );
    }
    let tip = SubProcess::FlowControl.index();
    let shake = SubProcess::Shake.index();
    // The shake's actions given to tipping's transitions (`shake_from_tip`).
    let mid_shake: Option<Vec<f64>> = (p.shake_from_tip).then(|| {
        let s = &spec.stages[shake];
        s.action_lower
            .iter()
            .zip(&s.action_upper)
            .map(|(lo, hi)| 0.5 * (lo + hi))
            .collect()
    });
    let mut kept = Vec::new();
    for (index, r) in parsed.records.into_iter().enumerate() {
        let as_shake = match &mid_shake {
            Some(action) if r.stage as usize == tip => Some(LogRecord {
                stage: shake as u32,
                action: action.clone(),
                ..r.clone()
            }),
            _ => None,
        };
        if p.stages.contains(&(r.stage as usize)) {
            check_record(spec, &r, &path, index)?;
            kept.push(r);
        }
        if let Some(s) = as_shake {
            check_record(spec, &s, &path, index)?;
            kept.push(s);
        }
    }
    if kept.is_empty() {
        return Err(LearnerError::Prior {
            path: path.display().to_string(),
            why: format!("it holds no transition of stages {:?}", p.stages),
        });
    }
    Ok(kept)
}

/// Checks that record `index` of the log at `path` fits the chain.
fn check_record(
    spec: &ChainSpec,
    r: &LogRecord,
    path: &Path,
    index: usize,
) -> Result<(), LearnerError> {
    check_dims(
        spec,
        r.stage,
        r.state.len(),
        r.action.len(),
        r.next_state.len(),
    )
    .map_err(|why| LearnerError::LogMismatch {
        path: path.display().to_string(),
        index,
        why,
    })
}

/// Opens (and if torn, cuts) the run's transition log and checks that every record fits
/// the chain.
fn open_log(run_dir: &Path, spec: &ChainSpec) -> Result<Opened, LearnerError> {
    let opened = TransitionLog::open(run_dir)?;
    if let Some((tail, kept)) = &opened.cut {
        tracing::warn!(
            offset = tail.offset,
            bytes = tail.len,
            why = %tail.why,
            kept = %kept.display(),
            "cut a torn record off the end of the transition log (a crash mid-write); \
             its bytes are kept aside"
        );
    }
    for (index, r) in opened.records.iter().enumerate() {
        check_record(spec, r, opened.log.path(), index)?;
    }
    Ok(opened)
}

/// The ack tracker of the stored `records` and of the refused transitions of the
/// rejection journal (opened, and if torn, cut).
fn open_tracker(
    run_dir: &Path,
    records: &[LogRecord],
) -> Result<(AckTracker, RejectionJournal), LearnerError> {
    let headers: Vec<_> = records.iter().map(LogRecord::header).collect();
    let mut tracker = AckTracker::from_stored(headers.iter());
    let (rejections, refused, torn) = RejectionJournal::open(run_dir)?;
    if torn > 0 {
        tracing::warn!(
            file = %rejections.path().display(),
            bytes = torn,
            "cut a torn line off the end of the rejection journal (a crash mid-write)"
        );
    }
    for r in &refused {
        tracker.mark_rejected(&r.header(), &r.reason);
    }
    Ok((tracker, rejections))
}

/// Stage `n` at start: its checkpoint if it fits the prior and logged samples (judged,
/// a rejected one logged), else a new model; with the stage's logged samples and what
/// its checkpoint was good for.
fn open_stage(
    config: &LearnerConfig,
    spec: &ChainSpec,
    models_dir: &Path,
    n: usize,
    records: &[LogRecord],
    prior: &[LogRecord],
) -> Result<(Stage, usize, CheckpointUse), LearnerError> {
    let dims = model_dims(spec, n);
    let logged: Vec<&LogRecord> = records.iter().filter(|r| r.stage as usize == n).collect();
    // What the model learns, in order: the earlier run's samples, then this run's.
    let history: Vec<&LogRecord> = prior
        .iter()
        .filter(|r| r.stage as usize == n)
        .chain(logged.iter().copied())
        .collect();
    let prior_n = history.len() - logged.len();
    let path = checkpoint_path(models_dir, n);
    let (model, used) = match std::fs::read(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => (None, CheckpointUse::Missing),
        Err(e) => (
            None,
            CheckpointUse::Rejected {
                why: format!("cannot read it: {e}"),
            },
        ),
        Ok(bytes) => judge_checkpoint(&bytes, config, (n, &spec.stages[n]), &history),
    };
    if let CheckpointUse::Rejected { why } = &used {
        tracing::warn!(
            file = %path.display(),
            "checkpoint not used ({why}); stage {n} is retrained from the log"
        );
    }
    let model = match model {
        Some(m) => m,
        None => new_model(config, n, dims.0, dims.1).map_err(|e| LearnerError::Model {
            stage: n,
            source: e,
        })?,
    };
    let last = logged.last();
    let stage = Stage {
        stale: model.num_samples() < history.len(),
        model,
        dims,
        checkpoint: path,
        retrains_since_checkpoint: 0,
        last_report: None,
        last_episode: last.map_or(0, |r| r.episode),
        last_time: last.map_or(0.0, |r| r.sim_time),
        prior: prior_n,
    };
    Ok((stage, logged.len(), used))
}

/// What each model lacks (`have[n]`: samples in stage n's model), in training order: the
/// prior samples first, then the log in order; with how many of them are prior ones.
fn pending_queue(
    prior: &[LogRecord],
    records: &[LogRecord],
    have: &[usize],
) -> (VecDeque<LogRecord>, usize) {
    let mut seen = vec![0usize; have.len()];
    let mut pending = VecDeque::new();
    let mut prior_waiting = 0;
    for (i, r) in prior.iter().chain(records).enumerate() {
        let n = r.stage as usize;
        if seen[n] >= have[n] {
            pending.push_back(r.clone());
            prior_waiting += usize::from(i < prior.len());
        }
        seen[n] += 1;
    }
    (pending, prior_waiting)
}

/// How each stage was set up at start.
#[derive(Debug, Clone, PartialEq)]
pub struct Startup {
    /// Records in the log.
    pub records: usize,
    /// Episodes seen in the log (distinct episode numbers).
    pub episodes: usize,
    /// Per stage: samples in the log and what its checkpoint was good for.
    pub stages: Vec<(usize, CheckpointUse)>,
    /// Per stage: samples of an earlier run it learns from first (model reuse).
    pub prior: Vec<usize>,
    /// Samples that must be (re)trained before the models are current.
    pub to_train: usize,
    /// Bytes of a torn tail that was cut off, and where they were saved.
    pub cut: Option<(u64, PathBuf)>,
}

/// The learner core.
#[derive(Debug)]
pub struct Learner {
    config: LearnerConfig,
    spec: ChainSpec,
    log: TransitionLog,
    rejections: RejectionJournal,
    tracker: AckTracker,
    /// (source, episode, stage) → seq of every stored transition.
    stored_stages: BTreeMap<(u32, u64, u32), u64>,
    stages: Vec<Stage>,
    pending: VecDeque<LogRecord>,
    /// Of `pending`, the earlier run's samples (at its front).
    prior_waiting: usize,
    /// Per stage with prior data: where that data lies.
    coverage: Vec<Option<Coverage>>,
    counters: Counters,
}

impl Learner {
    /// Opens the run directory: reads (and if torn, cuts) the log, rebuilds the ack
    /// tracker, loads or rebuilds each stage's model. Samples a checkpoint lacks are
    /// queued for training (see [`train_next`](Self::train_next)).
    pub fn open(run_dir: &Path, config: LearnerConfig) -> Result<(Self, Startup), LearnerError> {
        config.validate()?;
        let spec = config.spec();
        let models_dir = run_dir.join("models");
        std::fs::create_dir_all(&models_dir).map_err(|e| LearnerError::Dir {
            path: models_dir.display().to_string(),
            source: e,
        })?;
        let opened = open_log(run_dir, &spec)?;
        let records = &opened.records;
        let prior = read_prior(&config, &spec)?;
        let (tracker, rejections) = open_tracker(run_dir, records)?;
        let mut stages = Vec::with_capacity(spec.stages.len());
        let mut uses = Vec::with_capacity(spec.stages.len());
        let mut have = Vec::with_capacity(spec.stages.len());
        let mut prior_counts = Vec::with_capacity(spec.stages.len());
        for n in 0..spec.stages.len() {
            let (stage, logged, used) =
                open_stage(&config, &spec, &models_dir, n, records, &prior)?;
            have.push(stage.model.num_samples());
            prior_counts.push(stage.prior);
            stages.push(stage);
            uses.push((logged, used));
        }
        let (pending, prior_waiting) = pending_queue(&prior, records, &have);
        let coverage = (0..spec.stages.len())
            .map(|n| {
                let inputs: Vec<Vec<f64>> = prior
                    .iter()
                    .filter(|r| r.stage as usize == n)
                    .map(LogRecord::input)
                    .collect();
                Coverage::of(&inputs)
            })
            .collect();
        let episodes: BTreeSet<u64> = records.iter().map(|r| r.episode).collect();
        let stored_stages = records
            .iter()
            .map(|r| ((r.source, r.episode, r.stage), r.seq))
            .collect();
        let startup = Startup {
            records: records.len(),
            episodes: episodes.len(),
            stages: uses,
            prior: prior_counts,
            to_train: pending.len(),
            cut: opened.cut.map(|(t, p)| (t.len, p)),
        };
        Ok((
            Self {
                config,
                spec,
                log: opened.log,
                rejections,
                tracker,
                stored_stages,
                stages,
                pending,
                prior_waiting,
                coverage,
                counters: Counters::default(),
            },
            startup,
        ))
    }

    /// The configuration.
    pub fn config(&self) -> &LearnerConfig {
        &self.config
    }

    /// The chain of the configured feature set.
    pub fn spec(&self) -> &ChainSpec {
        &self.spec
    }

    /// Checks, classifies and (if new) appends `t` to the log and queues it for
    /// training. Not durable until [`commit`](Self::commit).
    pub fn ingest(&mut self, t: &Transition) -> Result<Ingest, LearnerError> {
        let h = &t.header;
        let arrival = self.tracker.accept(h);
        if arrival == Arrival::Duplicate {
            self.counters.duplicates += 1;
            return Ok(Ingest::Duplicate);
        }
        if let Some(&stored_seq) = self.stored_stages.get(&(h.source, h.episode, h.stage)) {
            let reason = format!(
                "episode {} stage {} of source {} is stored already (seq {stored_seq})",
                h.episode, h.stage, h.source
            );
            self.rejections.append(&Rejection::new(h, &reason))?;
            self.tracker.mark_rejected(h, &reason);
            self.counters.repeated += 1;
            return Ok(Ingest::Repeated { stored_seq });
        }
        if let Err(why) = check_dims(
            &self.spec,
            h.stage,
            t.state.as_slice().len(),
            t.action.as_slice().len(),
            t.next_state.as_slice().len(),
        ) {
            let reason = why.to_string();
            self.rejections.append(&Rejection::new(h, &reason))?;
            self.tracker.mark_rejected(h, &reason);
            self.counters.rejected += 1;
            return Ok(Ingest::Rejected { why });
        }
        let rec = LogRecord::from_transition(t);
        self.log.append(&rec)?;
        // Marked now so that a re-delivery in the same batch is a duplicate; the ack that
        // reports it is only built after `commit`.
        self.tracker.mark_stored(h);
        self.stored_stages
            .insert((h.source, h.episode, h.stage), h.seq);
        self.counters.stored += 1;
        if matches!(arrival, Arrival::Gap { .. }) {
            self.counters.gaps += 1;
        }
        if let Some(c) = &self.coverage[h.stage as usize] {
            let d = c.distance(&rec.input());
            if d > c.far() {
                self.counters.outside_prior += 1;
                tracing::warn!(
                    stage = h.stage,
                    episode = h.episode,
                    distance = format!("{d:.2}"),
                    far = format!("{:.2}", c.far()),
                    "a reused model was asked far outside the earlier run's data (its \
                     prediction there was an extrapolation); the sample is learned"
                );
            }
        }
        self.pending.push_back(rec);
        Ok(Ingest::Stored(arrival))
    }

    /// Makes every appended record durable. Call before publishing [`ack`](Self::ack).
    pub fn commit(&mut self) -> Result<(), LearnerError> {
        self.log.sync()?;
        Ok(self.rejections.sync()?)
    }

    /// The ack covering what is stored (durable once [`commit`](Self::commit) returned).
    pub fn ack(&self) -> Ack {
        self.tracker.ack()
    }

    /// The ack tracker.
    pub fn tracker(&self) -> &AckTracker {
        &self.tracker
    }

    /// True while samples wait for training.
    pub fn has_pending(&self) -> bool {
        !self.pending.is_empty()
    }

    /// Samples waiting for training.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Counters since start.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// Records in the log.
    pub fn logged(&self) -> u64 {
        self.log.records()
    }

    /// Samples in each stage's model.
    pub fn samples(&self) -> Vec<usize> {
        self.stages.iter().map(|s| s.model.num_samples()).collect()
    }

    /// Last mean-net training loss of each stage (None before any training here).
    pub fn losses(&self) -> Vec<Option<f64>> {
        self.stages
            .iter()
            .map(|s| s.last_report.filter(|r| r.trained).map(|r| r.mean.loss))
            .collect()
    }

    /// The current model of `stage`.
    pub fn model(&self, stage: usize) -> Option<&AnyModel> {
        self.stages.get(stage).map(|s| &s.model)
    }

    /// The current model of `stage` as a publishable update (None when it holds no
    /// sample).
    pub fn current(&self, stage: usize) -> Result<Option<Trained>, LearnerError> {
        let Some(s) = self.stages.get(stage) else {
            return Ok(None);
        };
        if s.model.num_samples() == 0 {
            return Ok(None);
        }
        let bytes = s
            .model
            .to_bytes()
            .map_err(|e| LearnerError::Model { stage, source: e })?;
        Ok(Some(Trained {
            stage,
            version: s.own_samples() as u64,
            report: s.last_report.unwrap_or_default(),
            bytes,
            kind: update_kind_code(s.model.kind()),
            dims: s.dims,
            episode: s.last_episode,
            sim_time: s.last_time,
            train_time: Duration::ZERO,
            episode_done: false,
        }))
    }

    /// Trains every waiting sample of the earlier run (`prior`), which wait before this
    /// run's own; returns how many were trained. Call it before any
    /// [`train_next`](Self::train_next).
    pub fn train_prior(&mut self) -> Result<usize, LearnerError> {
        let start = self.prior_waiting;
        while self.prior_waiting > 0 && !self.pending.is_empty() {
            let before = self.pending.len();
            self.train_next()?;
            let taken = before - self.pending.len();
            self.prior_waiting = self.prior_waiting.saturating_sub(taken);
        }
        self.prior_waiting = 0;
        Ok(start)
    }

    /// Trains on the oldest waiting sample (with `train_every_sample = false`: on every
    /// waiting sample of its stage at once), checkpoints if due, and returns the new
    /// model. `Ok(None)` when nothing waits or training failed (logged; the model is not
    /// published, the next sample retrains it).
    pub fn train_next(&mut self) -> Result<Option<Trained>, LearnerError> {
        let Some(first) = self.pending.pop_front() else {
            return Ok(None);
        };
        let n = first.stage as usize;
        let mut batch = vec![first];
        if !self.config.train_every_sample {
            let (same, rest): (VecDeque<_>, VecDeque<_>) = std::mem::take(&mut self.pending)
                .into_iter()
                .partition(|r| r.stage as usize == n);
            batch.extend(same);
            self.pending = rest;
        }
        let Some(last) = batch.last().cloned() else {
            return Ok(None);
        };
        let refs: Vec<&LogRecord> = batch.iter().collect();
        let stage = &mut self.stages[n];
        let start = Instant::now();
        let result = learn(&mut stage.model, &self.spec.stages[n], &refs);
        let train_time = start.elapsed();
        // Episode and time of the newest sample of this run (an earlier run's say nothing
        // about this one).
        let own = stage.own_samples() > 0;
        if own {
            stage.last_episode = last.episode;
            stage.last_time = last.sim_time;
        }
        stage.stale = true;
        let report = match result {
            Ok(r) => r,
            Err(e) => {
                self.counters.train_failures += 1;
                tracing::error!(
                    stage = n,
                    samples = stage.model.num_samples(),
                    error = %e,
                    "retrain failed; the model is not published"
                );
                return Ok(None);
            }
        };
        self.counters.retrains += 1;
        stage.last_report = Some(report);
        stage.retrains_since_checkpoint += 1;
        let bytes = stage.model.to_bytes().map_err(|e| LearnerError::Model {
            stage: n,
            source: e,
        })?;
        let every = self.config.checkpoint_every;
        if every > 0 && stage.retrains_since_checkpoint >= every {
            Self::write_checkpoint(stage, &bytes, &mut self.counters);
        }
        let trained = Trained {
            stage: n,
            version: stage.own_samples() as u64,
            report,
            bytes,
            kind: update_kind_code(stage.model.kind()),
            dims: stage.dims,
            episode: stage.last_episode,
            sim_time: stage.last_time,
            train_time,
            // Every branch ends in flow to amounts.
            episode_done: own && n == tasklevel_task::SubProcess::FlowToAmounts.index(),
        };
        let every = self.config.snapshot_every;
        if trained.episode_done && every > 0 && (last.episode + 1) % every == 0 {
            self.write_snapshot(last.episode + 1);
        }
        Ok(Some(trained))
    }

    /// Copies every stage's current model into `models/after-episode-<N>/` (N =
    /// `episodes`, four digits): what the planner held when it planned episode N, for a
    /// held-out evaluation of the learning curve (`launcher evaluate --after-episodes`).
    fn write_snapshot(&mut self, episodes: u64) {
        let Some(models_dir) = self.stages.first().and_then(|s| s.checkpoint.parent()) else {
            return;
        };
        let dir = models_dir.join(snapshot_dir_name(episodes));
        if let Err(e) = std::fs::create_dir_all(&dir) {
            tracing::warn!(dir = %dir.display(), error = %e, "model snapshot not written");
            return;
        }
        for (n, stage) in self.stages.iter().enumerate() {
            let written = stage
                .model
                .to_bytes()
                .map_err(|e| e.to_string())
                .and_then(|b| {
                    write_atomic(&checkpoint_path(&dir, n), &b).map_err(|e| e.to_string())
                });
            if let Err(e) = written {
                tracing::warn!(dir = %dir.display(), stage = n, error = %e, "model snapshot not written");
            }
        }
        tracing::info!(episodes, dir = %dir.display(), "model snapshot");
    }

    fn write_checkpoint(stage: &mut Stage, bytes: &[u8], counters: &mut Counters) {
        match write_atomic(&stage.checkpoint, bytes) {
            Ok(()) => {
                stage.stale = false;
                stage.retrains_since_checkpoint = 0;
                counters.checkpoints += 1;
            }
            Err(e) => tracing::warn!(
                file = %stage.checkpoint.display(),
                error = %e,
                "checkpoint not written (the log still has every sample)"
            ),
        }
    }

    /// Writes the checkpoint of every stage whose file lags its model (clean exit).
    pub fn flush_checkpoints(&mut self) -> Result<(), LearnerError> {
        for (n, stage) in self.stages.iter_mut().enumerate() {
            if stage.stale {
                let bytes = stage.model.to_bytes().map_err(|e| LearnerError::Model {
                    stage: n,
                    source: e,
                })?;
                Self::write_checkpoint(stage, &bytes, &mut self.counters);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;
    use crate::transitions_log::tests::Scratch;

    fn tiny() -> LearnerConfig {
        LearnerConfig {
            hidden: Some(vec![4]),
            max_updates: Some(20),
            ..LearnerConfig::default()
        }
    }

    fn feed(l: &mut Learner, seqs: std::ops::Range<u64>) {
        let spec = l.spec().clone();
        for seq in seqs {
            let t = synthetic::transition(&spec, 1, seq);
            assert!(matches!(l.ingest(&t).expect("ingest"), Ingest::Stored(_)));
        }
        l.commit().expect("commit");
        while l.train_next().expect("train").is_some() {}
    }

    /// Asserts that a stage's checkpoint was rejected for a reason mentioning `why`.
    fn assert_rejected(stage: &(usize, CheckpointUse), why: &str) {
        assert!(
            matches!(&stage.1, CheckpointUse::Rejected { why: w } if w.contains(why)),
            "{stage:?} is no rejection for {why:?}"
        );
    }

    fn bytes_of(l: &Learner) -> Vec<Vec<u8>> {
        (0..4)
            .map(|n| l.model(n).expect("stage").to_bytes().expect("bytes"))
            .collect()
    }

    #[test]
    fn duplicates_are_ignored_bad_dims_rejected_and_acks_cover_the_prefix() {
        let s = Scratch::new("ingest");
        let (mut l, st) = Learner::open(&s.0, tiny()).expect("open");
        assert_eq!(st.records, 0);
        let spec = l.spec().clone();
        let t0 = synthetic::transition(&spec, 1, 0);
        assert_eq!(l.ingest(&t0).expect("i"), Ingest::Stored(Arrival::New));
        assert_eq!(l.ingest(&t0).expect("i"), Ingest::Duplicate);
        let mut bad = synthetic::transition(&spec, 1, 1);
        bad.action.len = 1; // stage 1 takes two actions
        let t2 = synthetic::transition(&spec, 1, 2);
        assert_eq!(
            l.ingest(&t2).expect("i"),
            Ingest::Stored(Arrival::Gap { expected: 1 })
        );
        l.commit().expect("commit");
        let a = l.ack().for_source(1).copied().expect("source 1");
        assert_eq!((a.durable_seq, a.stored), (0, 2), "seq 1 is missing");
        assert!(matches!(
            l.ingest(&bad).expect("i"),
            Ingest::Rejected { .. }
        ));
        assert_eq!(
            l.ingest(&bad).expect("i"),
            Ingest::Duplicate,
            "answered once"
        );
        l.commit().expect("commit");
        let a = l.ack().for_source(1).copied().expect("source 1");
        assert_eq!(
            (a.durable_seq, a.stored, a.rejected, a.last_rejected_seq),
            (2, 2, 1, 1),
            "the refusal settles seq 1"
        );
        assert!(
            a.rejected_reason().contains("action"),
            "{}",
            a.rejected_reason()
        );
        assert_eq!(l.logged(), 2);
        let c = l.counters();
        assert_eq!((c.duplicates, c.rejected, c.gaps), (2, 1, 1));
        drop(l);
        // After a restart the refusal still answers seq 1, and nothing else changed.
        let (mut l, st) = Learner::open(&s.0, tiny()).expect("reopen");
        assert_eq!(st.records, 2);
        assert_eq!(l.ack().for_source(1).copied(), Some(a));
        assert_eq!(l.ingest(&bad).expect("i"), Ingest::Duplicate);
    }

    #[test]
    fn a_re_run_stage_is_answered_but_not_stored_again_even_after_a_restart() {
        let s = Scratch::new("repeat");
        let (mut l, _) = Learner::open(&s.0, tiny()).expect("open");
        let spec = l.spec().clone();
        for seq in 0..3 {
            let t = synthetic::transition(&spec, 1, seq);
            assert_eq!(l.ingest(&t).expect("i"), Ingest::Stored(Arrival::New));
        }
        // A restarted sender re-runs the episode of seq 1 and sends that stage again
        // under a new seq.
        let mut again = synthetic::transition(&spec, 1, 1);
        again.header.seq = 3;
        assert_eq!(
            l.ingest(&again).expect("i"),
            Ingest::Repeated { stored_seq: 1 }
        );
        l.commit().expect("commit");
        let a = l.ack().for_source(1).copied().expect("source 1");
        assert_eq!((a.durable_seq, a.stored, a.rejected), (3, 3, 1));
        assert!(a.rejected_reason().contains("stored already (seq 1)"));
        assert_eq!((l.logged(), l.counters().repeated), (3, 1));
        drop(l);
        let (mut l, _) = Learner::open(&s.0, tiny()).expect("reopen");
        assert_eq!(l.ack().for_source(1).copied(), Some(a));
        again.header.seq = 4;
        assert_eq!(
            l.ingest(&again).expect("i"),
            Ingest::Repeated { stored_seq: 1 },
            "known from the log after a restart"
        );
        assert_eq!(l.logged(), 3);
    }

    #[test]
    fn restart_reuses_current_checkpoints_and_retrains_only_what_is_missing() {
        let s = Scratch::new("restart");
        let (mut l, _) = Learner::open(&s.0, tiny()).expect("open");
        feed(&mut l, 0..8);
        // keep stage 0's checkpoint after 2 samples for the "behind" case
        let behind = std::fs::read(s.0.join("models/stage-0.model")).expect("ckpt");
        feed(&mut l, 8..12);
        assert_eq!(l.samples(), vec![3, 3, 3, 3]);
        let full = bytes_of(&l);
        drop(l);

        // every checkpoint current: nothing to train, identical models
        let (l, st) = Learner::open(&s.0, tiny()).expect("reopen");
        assert_eq!(st.records, 12);
        assert_eq!(st.to_train, 0);
        assert!(
            st.stages
                .iter()
                .all(|(n, u)| *n == 3 && *u == CheckpointUse::Current { samples: 3 })
        );
        assert_eq!(bytes_of(&l), full);
        let ack = l.ack();
        assert_eq!(ack.for_source(1).map(|a| a.durable_seq), Some(11));
        drop(l);

        // stage 0 behind by one, stage 1 missing, stage 2 damaged, stage 3 other settings
        let models = s.0.join("models");
        std::fs::write(models.join("stage-0.model"), &behind).expect("w");
        std::fs::remove_file(models.join("stage-1.model")).expect("rm");
        let mut b = std::fs::read(models.join("stage-2.model")).expect("r");
        let mid = b.len() / 2;
        b[mid] ^= 1;
        std::fs::write(models.join("stage-2.model"), &b).expect("w");
        let other = LearnerConfig {
            hidden: Some(vec![5]),
            ..tiny()
        };
        let s2 = Scratch::new("other");
        let (mut o, _) = Learner::open(&s2.0, other).expect("other");
        feed(&mut o, 0..12);
        let other_bytes = o.model(3).expect("m").to_bytes().expect("b");
        drop(o);
        std::fs::write(models.join("stage-3.model"), &other_bytes).expect("w");

        let (mut l, st) = Learner::open(&s.0, tiny()).expect("reopen");
        assert_eq!(
            st.stages[0].1,
            CheckpointUse::Behind {
                samples: 2,
                logged: 3
            }
        );
        assert_eq!(st.stages[1].1, CheckpointUse::Missing);
        assert_rejected(&st.stages[2], "checksum");
        assert_rejected(&st.stages[3], "settings");
        assert_eq!(st.to_train, 1 + 3 + 3 + 3);
        while l.train_next().expect("train").is_some() {}
        // the paper protocol is replayed sample by sample: bit-identical models
        assert_eq!(bytes_of(&l), full);
    }

    #[test]
    fn prequential_models_restart_from_checkpoints_bit_for_bit() {
        let preq = LearnerConfig {
            error_targets: tasklevel_models::ErrorTargets::Prequential,
            ..tiny()
        };
        let s = Scratch::new("restart-preq");
        let (mut l, _) = Learner::open(&s.0, preq.clone()).expect("open");
        let models = s.0.join("models");
        let ckpt = |n: usize| std::fs::read(models.join(format!("stage-{n}.model"))).expect("ckpt");
        feed(&mut l, 0..8);
        let untrained = ckpt(0); // 2 samples, no training yet: no residuals
        feed(&mut l, 8..16);
        let trained = ckpt(1); // 4 samples
        feed(&mut l, 16..24);
        let full = bytes_of(&l);
        drop(l);
        std::fs::write(models.join("stage-0.model"), &untrained).expect("w");
        std::fs::write(models.join("stage-1.model"), &trained).expect("w");
        let (mut l, st) = Learner::open(&s.0, preq.clone()).expect("reopen");
        assert_eq!(
            (st.stages[0].1.clone(), st.stages[1].1.clone()),
            (
                CheckpointUse::Behind {
                    samples: 2,
                    logged: 6
                },
                CheckpointUse::Behind {
                    samples: 4,
                    logged: 6
                }
            )
        );
        while l.train_next().expect("train").is_some() {}
        assert_eq!(bytes_of(&l), full);
        drop(l);
        // the paper's targets are other settings: rebuilt from the log
        let (_, st) = Learner::open(&s.0, tiny()).expect("reopen");
        assert_rejected(&st.stages[2], "settings");
    }

    #[test]
    fn a_checkpoint_of_other_samples_or_kind_is_rejected() {
        let s = Scratch::new("foreign");
        let (mut l, _) = Learner::open(&s.0, tiny()).expect("open");
        feed(&mut l, 0..4);
        drop(l);
        // a log with different samples under the same checkpoints
        std::fs::remove_file(s.0.join(crate::transitions_log::LOG_FILE)).expect("rm");
        let (mut l, _) = Learner::open(&s.0, tiny()).expect("open");
        let spec = l.spec().clone();
        let mut t = synthetic::transition(&spec, 1, 0);
        t.state.data[0] += 1.0;
        l.ingest(&t).expect("i");
        l.commit().expect("c");
        drop(l);
        let (_, st) = Learner::open(&s.0, tiny()).expect("open");
        assert_rejected(&st.stages[0], "sample 0");
        // stage 1's checkpoint holds a sample the log does not have
        assert_rejected(&st.stages[1], "holds 1");
        let lwr = LearnerConfig {
            model: crate::config::ModelChoice::Lwr,
            ..tiny()
        };
        let (_, st) = Learner::open(&s.0, lwr).expect("open");
        assert_rejected(&st.stages[0], "lwr");
    }

    #[test]
    fn a_log_of_another_feature_set_is_refused() {
        let s = Scratch::new("fs");
        let (mut l, _) = Learner::open(&s.0, tiny()).expect("open");
        feed(&mut l, 0..2);
        drop(l);
        let red = LearnerConfig {
            feature_set: tasklevel_task::FeatureSet::Redundant,
            ..tiny()
        };
        let err = Learner::open(&s.0, red).expect_err("mismatch");
        assert!(err.to_string().contains("record 0"), "{err}");
    }

    #[test]
    fn coalesced_training_adds_waiting_samples_of_a_stage_at_once() {
        let s = Scratch::new("coalesce");
        let cfg = LearnerConfig {
            train_every_sample: false,
            checkpoint_every: 0,
            ..tiny()
        };
        let (mut l, _) = Learner::open(&s.0, cfg).expect("open");
        let spec = l.spec().clone();
        for seq in 0..12 {
            l.ingest(&synthetic::transition(&spec, 1, seq)).expect("i");
        }
        l.commit().expect("c");
        let mut versions = Vec::new();
        while let Some(t) = l.train_next().expect("t") {
            versions.push((t.stage, t.version));
        }
        assert_eq!(versions, vec![(0, 3), (1, 3), (2, 3), (3, 3)]);
        assert!(
            !s.0.join("models/stage-0.model").exists(),
            "checkpoint_every 0"
        );
        l.flush_checkpoints().expect("flush");
        assert!(s.0.join("models/stage-0.model").exists());
    }

    #[test]
    fn prior_data_is_learned_first_bit_for_bit_and_left_out_of_the_versions() {
        let donor = Scratch::new("prior-donor");
        let (mut d, _) = Learner::open(&donor.0, tiny()).expect("open donor");
        feed(&mut d, 0..24); // 6 episodes of 4 stages
        let donor_stage2 = d.model(2).expect("stage").to_bytes().expect("bytes");
        drop(d);
        let donor_log = std::fs::read(donor.0.join(crate::transitions_log::LOG_FILE)).expect("log");

        let run = Scratch::new("prior-run");
        let config = LearnerConfig {
            prior: Some(crate::config::PriorData {
                log: donor.0.clone(),
                stages: vec![2, 3],
                shake_from_tip: false,
            }),
            ..tiny()
        };
        let (mut l, st) = Learner::open(&run.0, config.clone()).expect("open");
        assert_eq!((st.prior.clone(), st.to_train), (vec![0, 0, 6, 6], 12));
        let mut updates = Vec::new();
        while let Some(t) = l.train_next().expect("train") {
            updates.push((t.stage, t.version, t.episode, t.episode_done));
        }
        assert_eq!(updates.len(), 12);
        assert!(
            updates
                .iter()
                .all(|&(n, v, e, done)| n >= 2 && v == 0 && e == 0 && !done),
            "prior samples are no samples of this run: {updates:?}"
        );
        assert_eq!(l.samples(), vec![0, 0, 6, 6]);
        // The same samples in the same order with the same seed: the donor's model.
        assert_eq!(
            l.model(2).expect("stage").to_bytes().expect("b"),
            donor_stage2
        );
        assert!(l.current(0).expect("current").is_none());
        assert_eq!(l.current(2).expect("current").map(|t| t.version), Some(0));

        feed(&mut l, 0..8); // this run's first 2 episodes
        assert_eq!(l.samples(), vec![2, 2, 8, 8]);
        let v: Vec<_> = (0..4)
            .map(|n| {
                l.current(n)
                    .expect("current")
                    .map(|t| (t.version, t.episode))
            })
            .collect();
        assert_eq!(
            v,
            vec![Some((2, 1)); 4],
            "versions count this run's samples"
        );
        let before = bytes_of(&l);
        drop(l);

        // A restart reads the prior again and takes the checkpoints as current.
        let (l, st) = Learner::open(&run.0, config.clone()).expect("reopen");
        assert_eq!(st.to_train, 0);
        assert!(matches!(
            st.stages[2].1,
            CheckpointUse::Current { samples: 8 }
        ));
        assert_eq!(bytes_of(&l), before);
        drop(l);
        // Without the prior those checkpoints hold samples the run never logged.
        let (_, st) = Learner::open(&run.0, tiny()).expect("reopen without prior");
        assert_rejected(&st.stages[2], "holds 8 samples");
        assert_eq!(
            std::fs::read(donor.0.join(crate::transitions_log::LOG_FILE)).expect("log"),
            donor_log,
            "the donor's log is only read"
        );
    }

    #[test]
    fn shaking_can_start_from_tippings_flow_samples_at_the_middle_of_its_bounds() {
        let donor = Scratch::new("prior-tip-donor");
        let (mut d, _) = Learner::open(&donor.0, tiny()).expect("open donor");
        feed(&mut d, 0..24); // 6 tipping episodes
        drop(d);
        let prior = |shake_from_tip| crate::config::PriorData {
            log: donor.0.clone(),
            stages: vec![3],
            shake_from_tip,
        };
        let both = LearnerConfig {
            strategies: vec![
                tasklevel_task::Strategy::Tip,
                tasklevel_task::Strategy::Shake,
            ],
            prior: Some(prior(true)),
            ..tiny()
        };
        let spec = both.spec();
        let read = read_prior(&both, &spec).expect("prior");
        let shake: Vec<&LogRecord> = read.iter().filter(|r| r.stage == 4).collect();
        let tip: Vec<&LogRecord> = read.iter().filter(|r| r.stage == 2).collect();
        assert_eq!((shake.len(), tip.len()), (6, 0), "stage 2 is not listed");
        let s = &spec.stages[4];
        for r in &shake {
            assert_eq!(r.action.len(), 2);
            for (i, a) in r.action.iter().enumerate() {
                assert!((a - 0.5 * (s.action_lower[i] + s.action_upper[i])).abs() < 1e-12);
            }
        }
        let run = Scratch::new("prior-tip-run");
        let (_, st) = Learner::open(&run.0, both.clone()).expect("open");
        assert_eq!(st.prior, vec![0, 0, 0, 6, 6]);
        // Tipping only: there is no shaking model to start.
        let err = LearnerConfig {
            prior: Some(prior(true)),
            ..tiny()
        }
        .validate()
        .expect_err("tip only");
        assert!(err.to_string().contains("needs \"shake\""), "{err}");
    }

    #[test]
    fn samples_far_outside_a_reused_stage_s_data_are_counted_and_still_learned() {
        let donor = Scratch::new("prior-cover-donor");
        let (mut d, _) = Learner::open(&donor.0, tiny()).expect("open donor");
        feed(&mut d, 0..24); // 6 episodes
        drop(d);
        let run = Scratch::new("prior-cover-run");
        let config = LearnerConfig {
            prior: Some(crate::config::PriorData {
                log: donor.0.clone(),
                stages: vec![2],
                shake_from_tip: false,
            }),
            ..tiny()
        };
        let (mut l, _) = Learner::open(&run.0, config).expect("open");
        l.train_prior().expect("prior");
        // The donor's own episodes again: inside its data, on every stage.
        feed(&mut l, 0..8);
        assert_eq!(l.counters().outside_prior, 0);
        // Stage 2 of episode 2 with its state moved far off; stage 0's moved as far is
        // no reused stage.
        let spec = l.spec().clone();
        for seq in [8, 10] {
            let mut t = synthetic::transition(&spec, 1, seq);
            let far: Vec<f64> = t.state.as_slice().iter().map(|v| v + 50.0).collect();
            t.state = tasklevel_msgs::StateVec::from_slice(&far).expect("state");
            assert!(matches!(l.ingest(&t).expect("ingest"), Ingest::Stored(_)));
        }
        assert_eq!(l.counters().outside_prior, 1);
        assert_eq!(l.counters().stored, 10, "learned all the same");
    }

    #[test]
    fn unusable_prior_data_is_refused_naming_the_problem() {
        let donor = Scratch::new("prior-bad");
        let (mut d, _) = Learner::open(&donor.0, tiny()).expect("open donor");
        feed(&mut d, 0..2); // stages 0 and 1 only
        drop(d);
        let with = |log: PathBuf, stages: Vec<usize>| LearnerConfig {
            prior: Some(crate::config::PriorData {
                log,
                stages,
                shake_from_tip: false,
            }),
            ..tiny()
        };
        let run = Scratch::new("prior-bad-run");
        let cases = [
            (
                with(donor.0.clone(), vec![3]),
                "no transition of stages [3]",
            ),
            (with(donor.0.clone(), vec![4]), "stage 4 does not exist"),
            (with(donor.0.clone(), vec![]), "prior.stages is empty"),
            (with(donor.0.clone(), vec![1, 1]), "twice"),
            (
                with(donor.0.join("nothing.log"), vec![1]),
                "no transition log",
            ),
        ];
        for (config, needle) in cases {
            let err = Learner::open(&run.0, config.clone())
                .expect_err(needle)
                .to_string();
            assert!(err.contains(needle), "{:?} gave {err}", config.prior);
        }
        // A log file given directly works as well as its directory.
        let file = with(donor.0.join(crate::transitions_log::LOG_FILE), vec![0]);
        let (_, st) = Learner::open(&run.0, file).expect("a log file");
        assert_eq!(st.prior, vec![1, 0, 0, 0]);
    }
}
