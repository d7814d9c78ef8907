//! Plan requests across hosts, each side in a thread of its own.
//!
//! - Imported ([`serve_remote_planner`]): this host has no planner. The tunnel serves
//!   the plan service on the local bus and asks Zenoh (`tasklevel/<run>/plans`) for
//!   each request, retrying until a planner answers or the request's deadline passes.
//! - Exported ([`answer_remote_requests`]): this host has the planner. A Zenoh
//!   queryable takes the other hosts' requests and asks the local planner with a client
//!   of the request's own source (the planner keys what it remembers by source).

use crate::config::key;
use crate::link::decode;
use crate::{Counts, Stop, terminated};
use anyhow::{Result, anyhow};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use tasklevel_bus::{Bus, BusError, PlanClient, WaitMode};
use tasklevel_msgs::wire::to_bytes;
use tasklevel_msgs::{PlanRequest, PlanResponse};
use zenoh::Wait;

/// How long a request whose planner is not reachable waits before asking again.
const RETRY_EVERY: Duration = Duration::from_millis(20);

/// Serves the local plan service with the planner of another host, until SIGTERM/SIGINT
/// or `stop`.
pub(crate) fn serve_remote_planner(
    bus: &Bus,
    session: &zenoh::Session,
    run: &str,
    stop: &Stop,
    counts: &Counts,
) -> Result<()> {
    let mut server = bus.plan_server()?;
    let plans = key(run, "plans");
    while !stop.is_set() {
        let pending = match server.recv_timeout(bus, Duration::from_millis(100), WaitMode::Blocking)
        {
            Ok(Some(p)) => p,
            Ok(None) => continue,
            Err(BusError::Terminated) => return Ok(()),
            Err(e) => return Err(e.into()),
        };
        let request = *pending.request();
        let deadline = Duration::from_millis(u64::from(request.deadline_ms.max(1)));
        let start = Instant::now();
        let mut answer = None;
        while answer.is_none() && pending.client_waiting() && !stop.is_set() {
            let left = deadline.saturating_sub(start.elapsed());
            if left.is_zero() {
                break;
            }
            let replies = session
                .get(plans.clone())
                .payload(to_bytes(&request))
                .timeout(left)
                .wait()
                .map_err(|e| anyhow!("Zenoh query on {plans}: {e}"))?;
            while let Ok(reply) = replies.recv() {
                match reply.result() {
                    Ok(sample) => match decode::<PlanResponse>(&sample.payload().to_bytes()) {
                        Ok(resp) => {
                            answer = Some(resp);
                            break;
                        }
                        Err(why) => {
                            counts.refused();
                            tracing::warn!(error = %why, "refused a plan response from Zenoh");
                        }
                    },
                    Err(e) => tracing::debug!(
                        error = %String::from_utf8_lossy(&e.payload().to_bytes()),
                        "the remote tunnel could not get a plan"
                    ),
                }
            }
            if answer.is_none() {
                // No planner reachable yet (or it failed): ask again shortly.
                if terminated(bus.sleep(RETRY_EVERY))? {
                    return Ok(());
                }
            }
        }
        match answer {
            Some(resp) => {
                pending.respond(&server, resp)?;
                counts.inward(1);
            }
            None => tracing::warn!(
                source = request.header.source,
                episode = request.header.episode,
                stage = request.header.stage,
                "no planner answered across the tunnel before the request's deadline"
            ),
        }
    }
    Ok(())
}

/// Answers the other hosts' plan requests with the local planner, until SIGTERM/SIGINT
/// or `stop`.
pub(crate) fn answer_remote_requests(
    bus: &Bus,
    session: &zenoh::Session,
    run: &str,
    stop: &Stop,
    counts: &Counts,
) -> Result<()> {
    let plans = key(run, "plans");
    let queryable = session
        .declare_queryable(plans.clone())
        .wait()
        .map_err(|e| anyhow!("declaring the Zenoh queryable {plans}: {e}"))?;
    // One client per source: the client stamps its own source on what it sends.
    let mut clients: BTreeMap<u32, PlanClient> = BTreeMap::new();
    while !stop.is_set() {
        let query = match queryable.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(q)) => q,
            Ok(None) => {
                if terminated(bus.sleep(Duration::ZERO))? {
                    return Ok(());
                }
                continue;
            }
            Err(e) => return Err(anyhow!("the Zenoh queryable {plans} closed: {e}")),
        };
        let bytes = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let request = match decode::<PlanRequest>(&bytes) {
            Ok(r) => r,
            Err(why) => {
                counts.refused();
                tracing::warn!(error = %why, "refused a plan request from Zenoh");
                let _ = query.reply_err(format!("refused: {why}")).wait();
                continue;
            }
        };
        let source = request.header.source;
        let client = match clients.entry(source) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => e.insert(bus.plan_client(source)?),
        };
        let deadline = Duration::from_millis(u64::from(request.deadline_ms.max(1)));
        match client.request(bus, request, deadline, WaitMode::Blocking) {
            Ok(resp) => {
                if let Err(e) = query
                    .reply(query.key_expr().clone(), to_bytes(&resp))
                    .wait()
                {
                    tracing::warn!(error = %e, "the plan reply did not go out");
                }
                counts.out(1);
            }
            Err(BusError::Terminated) => return Ok(()),
            Err(e) => {
                tracing::warn!(source, error = %e, "the local planner did not answer");
                let _ = query.reply_err(format!("no plan: {e}")).wait();
            }
        }
    }
    Ok(())
}
