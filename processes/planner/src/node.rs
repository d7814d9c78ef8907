//! The planner on the bus: subscribes to every stage's model updates and to the episode
//! summaries, and answers plan requests (in lock-step once the models have caught up with
//! the samples a request says were sent, or at its deadline, flagged late).

use crate::config::PlannerConfig;
use crate::memory::EpisodeMemory;
use crate::planning::PlannerCore;
use anyhow::Result;
use std::path::Path;
use std::time::{Duration, Instant};
use tasklevel_bus::{BlobSubscriber, Bus, BusError, PendingPlan};
use tasklevel_msgs::{EPISODES, EpisodeSummary, PlanRequest, PlanResponse, model_service};

struct Waiting {
    plan: PendingPlan<PlanRequest, PlanResponse>,
    since: Instant,
}

/// Serves until SIGTERM/SIGINT (Ok) or until `max_requests` are answered (tests). With
/// `run_dir`, finished episodes are remembered there across restarts.
pub fn run(
    config: PlannerConfig,
    bus: &Bus,
    run_dir: Option<&Path>,
    max_requests: Option<u64>,
) -> Result<()> {
    let mut core = PlannerCore::new(config)?;
    let mut memory = match run_dir {
        Some(dir) => {
            let (memory, past) = EpisodeMemory::open(dir)?;
            for e in &past {
                core.remember(e);
            }
            if !past.is_empty() {
                tracing::info!(episodes = core.past_episodes(), "remembered past episodes");
            }
            Some(memory)
        }
        None => None,
    };
    let stages = core.spec.stages.len();
    // Listeners first, then the server that announces us.
    let mut models: Vec<BlobSubscriber> = (0..stages)
        .map(|n| bus.blob_subscriber(&model_service(n)))
        .collect::<Result<_, _>>()?;
    let mut episodes = bus.replaying_subscriber::<EpisodeSummary>(EPISODES)?;
    let mut server = bus.plan_server()?;
    let timeout = Duration::from_millis(core.config.lock_step_timeout_ms);
    let mut waiting: Vec<Waiting> = Vec::new();
    let mut answered = 0u64;
    tracing::info!(feature_set = %core.spec.feature_set, lock_step = core.config.lock_step, "planner ready");
    loop {
        let mut listeners = vec![server.listener(), episodes.listener()];
        listeners.extend(models.iter().map(|m| m.listener()));
        match bus.wait_any(&listeners, Duration::from_millis(100)) {
            Ok(_) => {}
            Err(BusError::Terminated) => {
                tracing::info!(answered, "terminated; stopping");
                return Ok(());
            }
            Err(e) => return Err(e.into()),
        }
        server.clear_events();
        episodes.clear_events();
        for (n, sub) in models.iter_mut().enumerate() {
            sub.clear_events();
            while let Some(r) = sub
                .try_recv_with(|h, bytes| core.accept_model(h, bytes).map(|new| (new, h.version)))?
            {
                match r {
                    Ok((true, v)) => tracing::debug!(stage = n, version = v, "model updated"),
                    Ok((false, _)) => {}
                    Err(e) => {
                        tracing::warn!(stage = n, error = %format!("{e:#}"), "model update refused")
                    }
                }
            }
        }
        while let Some(s) = episodes.try_recv()? {
            if core.remembers(s.header.source, s.header.episode) {
                // Replayed to a restarted planner, or re-sent by a restarted sender.
                tracing::debug!(
                    source = s.header.source,
                    episode = s.header.episode,
                    "summary known already"
                );
                continue;
            }
            let e = core.accept_episode(&s);
            if let Some(m) = memory.as_mut() {
                m.append(&e)?;
            }
        }
        while let Some(p) = server.try_recv()? {
            waiting.push(Waiting {
                plan: p,
                since: Instant::now(),
            });
        }
        let mut still = Vec::with_capacity(waiting.len());
        for w in waiting.drain(..) {
            let req = *w.plan.request();
            let ready = core.ready(&req);
            let late = w.since.elapsed()
                >= timeout.min(Duration::from_millis(req.deadline_ms.max(1) as u64));
            if !w.plan.client_waiting() {
                tracing::warn!(
                    episode = req.header.episode,
                    stage = req.header.stage,
                    "requester gave up; dropping request"
                );
                continue;
            }
            if !(ready || late) {
                still.push(w);
                continue;
            }
            if late && !ready {
                tracing::warn!(
                    episode = req.header.episode,
                    stage = req.header.stage,
                    "lock-step wait timed out; planning with the models at hand"
                );
            }
            let waited = w.since.elapsed();
            let mut resp = core.answer(&req, late && !ready);
            resp.stats.wait_time_us = w.since.elapsed().as_micros() as u64;
            let kind = if resp.exploratory_stages != 0 {
                "exploratory"
            } else {
                "planned"
            };
            tracing::info!(
                source = req.header.source,
                episode = req.header.episode,
                stage = req.header.stage,
                kind,
                strategy = tasklevel_task::Strategy::from_index(resp.strategy as usize)
                    .map_or("?", |s| s.name()),
                expected_return = format!("{:.4}", resp.expected_return),
                plan_ms = format!("{:.1}", resp.stats.plan_time_us as f64 / 1e3),
                waited_ms = format!("{:.1}", waited.as_secs_f64() * 1e3),
                "plan"
            );
            if let Err(e) = w.plan.respond(&server, resp) {
                tracing::warn!(error = %e, "could not send the plan");
            }
            answered += 1;
        }
        waiting = still;
        if max_requests.is_some_and(|m| answered >= m) {
            return Ok(());
        }
    }
}
