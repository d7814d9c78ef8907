//! The learner on the bus: receives transitions, stores and acks them, retrains and
//! publishes each stage's model, serves late joiners, and stops cleanly on SIGTERM.
//!
//! Loop: hand the latest ack/models to joiners → drain every queued transition (store,
//! one fsync, ack) → train one waiting sample and publish it (then loop again, so new
//! transitions are acked between retrains) → when nothing is left, sleep on the
//! transition listener and the joiners' ready events.

use crate::config::LearnerConfig;
use crate::learner::{Ingest, Learner, Trained};
use crate::stage::CheckpointUse;
use anyhow::{Context, Result};
use std::path::Path;
use std::time::{Duration, Instant};
use tasklevel_bus::{Arrival, BlobPublisher, Bus, BusError, Publisher, Subscriber};
use tasklevel_msgs::{ACKS, Ack, Header, ModelUpdate, TRANSITIONS, Transition, model_service};

/// Longest sleep without an event (the loop also re-checks joiners then).
const IDLE_WAKE: Duration = Duration::from_millis(500);

/// On SIGTERM, samples stored but not yet trained are trained first for at most this
/// long (the launcher waits 10 s before a SIGKILL), so a run's final checkpoints hold
/// every sample it stored, whenever the stop came.
const STOP_TRAINING_BUDGET: Duration = Duration::from_secs(8);

struct Ports {
    transitions: Subscriber<Transition>,
    acks: Publisher<Ack>,
    models: Vec<BlobPublisher>,
}

fn publish(ports: &mut Ports, t: &Trained, source: u32) -> Result<()> {
    send_model(&mut ports.models[t.stage], t, source)
}

fn send_model(port: &mut BlobPublisher, t: &Trained, source: u32) -> Result<()> {
    let header = ModelUpdate {
        header: Header::new(source, 0, t.episode, t.stage as u32, t.sim_time),
        version: t.version,
        kind: t.kind,
        input_dim: t.dims.0 as u32,
        output_dim: t.dims.1 as u32,
        checksum: 0,
        payload_len: 0,
    };
    port.send(header, &t.bytes)
        .with_context(|| format!("publishing the stage {} model", t.stage))?;
    Ok(())
}

fn fmt_losses(l: &[Option<f64>]) -> String {
    let parts: Vec<String> = l
        .iter()
        .map(|x| x.map_or("-".into(), |v| format!("{v:.3e}")))
        .collect();
    format!("[{}]", parts.join(", "))
}

/// Receives everything queued; returns (answered: stored or rejected, duplicates seen).
fn drain(ports: &mut Ports, learner: &mut Learner) -> Result<(u64, u64)> {
    let (mut stored, mut dups) = (0, 0);
    while let Some(t) = ports.transitions.try_recv()? {
        let h = t.header;
        let _transition = tracing::info_span!(
            "transition",
            source = h.source,
            seq = h.seq,
            episode = h.episode,
            stage = h.stage
        )
        .entered();
        match learner.ingest(&t)? {
            Ingest::Stored(arrival) => {
                stored += 1;
                if let Arrival::Gap { expected } = arrival {
                    tracing::warn!(
                        expected,
                        "gap in the sequence: stored; the ack waits for the missing ones"
                    );
                }
                tracing::debug!("transition stored");
            }
            Ingest::Duplicate => {
                dups += 1;
                tracing::debug!("duplicate ignored");
            }
            Ingest::Repeated { stored_seq } => {
                stored += 1;
                tracing::info!(
                    stored_seq,
                    "stage of a re-run episode is stored already: not stored again"
                );
            }
            Ingest::Rejected { why } => {
                // Answered: recorded in the rejection journal and acked as rejected, so
                // the sender drops it; a re-send of it is a duplicate from now on.
                stored += 1;
                tracing::warn!(error = %why, "transition rejected: not stored; acked as rejected");
            }
        }
    }
    if stored > 0 {
        learner.commit()?;
    }
    Ok((stored, dups))
}

fn describe_startup(st: &crate::learner::Startup) -> String {
    let parts: Vec<String> = st
        .stages
        .iter()
        .enumerate()
        .map(|(n, (logged, u))| match u {
            CheckpointUse::Missing if *logged == 0 => format!("stage {n}: empty"),
            CheckpointUse::Missing => format!("stage {n}: no checkpoint, {logged} to train"),
            CheckpointUse::Current { samples } => {
                format!("stage {n}: checkpoint current ({samples})")
            }
            CheckpointUse::Behind { samples, logged } => {
                format!("stage {n}: checkpoint has {samples} of {logged}")
            }
            CheckpointUse::Rejected { .. } => {
                format!("stage {n}: checkpoint rejected, {logged} to train")
            }
        })
        .collect();
    parts.join("; ")
}

/// Runs the learner on `bus` until SIGTERM/SIGINT: its transition log, checkpoints and
/// rejection journal are in `run_dir` (created if missing). [`open`], then [`serve`].
pub fn run(config: LearnerConfig, bus: &Bus, run_dir: &Path) -> Result<()> {
    serve(open(config, run_dir)?, bus)
}

/// Opens the run directory's log and checkpoints (retraining what they lack), before
/// anything is on the bus: a learner killed while it loads leaves no half-made ports.
pub fn open(config: LearnerConfig, run_dir: &Path) -> Result<Learner> {
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("creating the run directory {}", run_dir.display()))?;
    let described = config.describe_model();
    let (learner, startup) = Learner::open(run_dir, config)?;
    tracing::info!(
        "loaded {} transitions ({} episodes) from {}; {}; {}",
        startup.records,
        startup.episodes,
        run_dir.join(crate::transitions_log::LOG_FILE).display(),
        describe_startup(&startup),
        if startup.to_train == 0 {
            "no retrain needed".to_string()
        } else {
            format!("{} sample(s) to train", startup.to_train)
        }
    );
    tracing::info!(model = %described, feature_set = %learner.config().feature_set, "learner settings");
    let mut learner = learner;
    if let Some(p) = &learner.config().prior {
        tracing::info!(
            file = %p.log_file().display(),
            samples = ?startup.prior,
            "stages {:?} learn first from an earlier run's transitions",
            p.stages
        );
        // Before the ports go up, so the models are published before the senders are
        // told the learner is there: the first plan stands on them.
        let start = Instant::now();
        let trained = learner.train_prior()?;
        tracing::info!(
            trained,
            seconds = format!("{:.1}", start.elapsed().as_secs_f64()),
            "trained on the earlier run's transitions"
        );
    }
    Ok(learner)
}

/// Serves transitions and model updates on `bus` with an opened learner until
/// SIGTERM/SIGINT.
pub fn serve(mut learner: Learner, bus: &Bus) -> Result<()> {
    let source = learner.config().source;
    // The models and the ack go out before the transition subscriber announces the
    // learner: a sender starts its episodes once it sees that subscriber, and its first
    // plan then finds every model in place (those of an earlier run's data too).
    let mut acks = bus.latest_publisher::<Ack>(ACKS, source)?;
    let mut models: Vec<BlobPublisher> = (0..learner.spec().stages.len())
        .map(|n| bus.blob_publisher(&model_service(n), source))
        .collect::<Result<_, _>>()?;
    for (n, port) in models.iter_mut().enumerate() {
        if let Some(t) = learner.current(n)? {
            send_model(port, &t, source)?;
        }
    }
    acks.send(learner.ack())?;
    let mut ports = Ports {
        transitions: bus.lossless_subscriber::<Transition>(TRANSITIONS)?,
        acks,
        models,
    };
    tracing::info!(
        prefix = bus.prefix(),
        "serving: ports up, current ack and models published"
    );
    let result = main_loop(bus, &mut ports, &mut learner, source);
    // Checkpoint what lags (clean exit), even after an error of the loop.
    let flushed = learner.flush_checkpoints();
    let c = learner.counters();
    tracing::info!(
        logged = learner.logged(),
        stored = c.stored,
        duplicates = c.duplicates,
        rejected = c.rejected,
        repeated = c.repeated,
        rejected_by_bus = ports.transitions.stats().rejected,
        retrains = c.retrains,
        train_failures = c.train_failures,
        outside_prior = c.outside_prior,
        untrained = learner.pending(),
        "learner stopped"
    );
    result?;
    flushed?;
    Ok(())
}

/// Stores every queued transition, then acks what changed.
fn drain_and_ack(ports: &mut Ports, learner: &mut Learner) -> Result<()> {
    let (stored, dups) = drain(ports, learner)?;
    if stored > 0 || dups > 0 {
        // After duplicates too: a re-sending sender evidently missed the last ack.
        ports.acks.send(learner.ack())?;
    }
    Ok(())
}

fn main_loop(bus: &Bus, ports: &mut Ports, learner: &mut Learner, source: u32) -> Result<()> {
    let mut last_episode_log = Instant::now();
    loop {
        // A joiner gets the history at once, but no data event comes with it: send the
        // current ack/model again so that a subscriber asleep in a wait wakes up too.
        if ports.acks.serve_joiners()? {
            ports.acks.send(learner.ack())?;
        }
        for n in 0..ports.models.len() {
            if ports.models[n].serve_joiners()?
                && let Some(t) = learner.current(n)?
            {
                tracing::debug!(stage = n, version = t.version, "model re-sent to a joiner");
                publish(ports, &t, source)?;
            }
        }
        drain_and_ack(ports, learner)?;
        if learner.has_pending() {
            if let Some(t) = learner.train_next()? {
                tracing::debug!(
                    stage = t.stage,
                    version = t.version,
                    trained = t.report.trained,
                    loss = t.report.mean.loss,
                    err_loss = t.report.error.loss,
                    updates = t.report.mean.updates,
                    ms = format!("{:.1}", t.train_time.as_secs_f64() * 1e3),
                    "retrained"
                );
                publish(ports, &t, source)?;
                if t.episode_done {
                    tracing::info!(
                        episode = t.episode,
                        samples = ?learner.samples(),
                        loss = %fmt_losses(&learner.losses()),
                        ms = format!("{:.1}", t.train_time.as_secs_f64() * 1e3),
                        "episode learned"
                    );
                    last_episode_log = Instant::now();
                }
            }
            if learner.has_pending() && last_episode_log.elapsed() > Duration::from_secs(10) {
                tracing::info!(
                    waiting = learner.pending(),
                    samples = ?learner.samples(),
                    "catching up"
                );
                last_episode_log = Instant::now();
            }
            // SIGTERM is only seen in a wait: look between retrains.
            match bus.sleep(Duration::ZERO) {
                Err(BusError::Terminated) => return train_what_waits(ports, learner, source),
                Err(e) => return Err(e.into()),
                Ok(()) => continue,
            }
        }
        let mut listeners = vec![ports.transitions.listener(), ports.acks.ready_listener()];
        listeners.extend(ports.models.iter().map(|m| m.ready_listener()));
        match bus.wait_any(&listeners, IDLE_WAKE) {
            Ok(_) => ports.transitions.clear_events(),
            Err(BusError::Terminated) => return train_what_waits(ports, learner, source),
            Err(e) => return Err(e.into()),
        }
    }
}

/// After SIGTERM: stores what is queued, then trains (and publishes) the samples still
/// waiting, for at most [`STOP_TRAINING_BUDGET`].
fn train_what_waits(ports: &mut Ports, learner: &mut Learner, source: u32) -> Result<()> {
    drain_and_ack(ports, learner)?;
    let start = Instant::now();
    let waiting = learner.pending();
    while learner.has_pending() && start.elapsed() < STOP_TRAINING_BUDGET {
        if let Some(t) = learner.train_next()? {
            publish(ports, &t, source)?;
        }
    }
    if waiting > 0 {
        tracing::info!(
            trained = waiting - learner.pending(),
            untrained = learner.pending(),
            ms = format!("{:.1}", start.elapsed().as_secs_f64() * 1e3),
            "terminated; trained the samples that waited"
        );
    }
    Ok(())
}
