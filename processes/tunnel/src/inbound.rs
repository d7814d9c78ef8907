//! Zenoh → local bus: the imported streams are checked (length, contract, checksum)
//! and published on the local bus exactly as they were sent (their source and seq
//! kept, so the learner's duplicate check and the senders' acks work across hosts).
//! At start and every second the exporter's kept state is asked for, so a (re)started
//! tunnel or a dropped link loses no ack, summary or model for good.

use crate::config::{Service, TunnelConfig, key};
use crate::link::{decode, model_from_bytes, model_id};
use crate::{Counts, Stop, terminated};
use anyhow::{Result, anyhow};
use std::collections::BTreeSet;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tasklevel_bus::{BlobPublisher, Bus, Publisher};
use tasklevel_msgs::model_service;
use tasklevel_msgs::{ACKS, Ack, EPISODES, EpisodeSummary, TRANSITIONS, Transition};
use zenoh::Wait;

/// How often the exporter's kept state is asked for again.
const SYNC_EVERY: Duration = Duration::from_secs(1);

/// Bytes that came in on one key: which service (and stage, for models).
struct Arrival {
    service: Service,
    stage: usize,
    bytes: Vec<u8>,
}

/// The imported streams' local publishers and what was published last.
pub(crate) struct Inbound {
    session: zenoh::Session,
    tx: mpsc::Sender<Arrival>,
    rx: mpsc::Receiver<Arrival>,
    /// Kept alive: dropping a subscriber undeclares it.
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    /// `(service, stage, state key)` to ask for at start and every [`SYNC_EVERY`].
    state_keys: Vec<(Service, usize, String)>,
    transitions: Option<Publisher<Transition>>,
    acks: Option<Publisher<Ack>>,
    episodes: Option<Publisher<EpisodeSummary>>,
    /// One per stage when models are imported.
    models: Vec<BlobPublisher>,
    last_ack: Option<Ack>,
    summaries_seen: BTreeSet<(u32, u64)>,
    /// The [`model_id`] of each stage's last model published.
    last_models: Vec<Option<[u8; 12]>>,
}

impl Inbound {
    /// Opens the local publishers and the Zenoh subscribers of `config.import` (plans
    /// aside: see [`crate::plans`]).
    pub(crate) fn open(bus: &Bus, session: &zenoh::Session, config: &TunnelConfig) -> Result<Self> {
        let run = config.run.as_str();
        let (tx, rx) = mpsc::channel();
        let mut wanted: Vec<(Service, usize, String)> = Vec::new();
        let imports = |s: Service| config.import.contains(&s);
        for s in [Service::Transitions, Service::Acks, Service::Episodes] {
            if imports(s) {
                wanted.push((s, 0, s.name().to_string()));
            }
        }
        if imports(Service::Models) {
            for n in 0..config.stages {
                wanted.push((Service::Models, n, format!("models/{n}")));
            }
        }
        let mut subscribers = Vec::new();
        let mut state_keys = Vec::new();
        for (service, stage, what) in wanted {
            let k = key(run, &what);
            let to = tx.clone();
            let sub = session
                .declare_subscriber(k.clone())
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes().into_owned();
                    // A closed channel means the tunnel is stopping.
                    let _ = to.send(Arrival {
                        service,
                        stage,
                        bytes,
                    });
                })
                .wait()
                .map_err(|e| anyhow!("declaring the Zenoh subscriber {k}: {e}"))?;
            subscribers.push(sub);
            if service != Service::Transitions {
                state_keys.push((service, stage, key(run, &format!("{what}/state"))));
            }
        }
        Ok(Self {
            session: session.clone(),
            tx,
            rx,
            _subscribers: subscribers,
            state_keys,
            transitions: imports(Service::Transitions)
                .then(|| bus.lossless_publisher(TRANSITIONS, 0))
                .transpose()?,
            acks: imports(Service::Acks)
                .then(|| bus.latest_publisher(ACKS, 0))
                .transpose()?,
            episodes: imports(Service::Episodes)
                .then(|| bus.replaying_publisher(EPISODES, 0))
                .transpose()?,
            models: if imports(Service::Models) {
                (0..config.stages)
                    .map(|n| bus.blob_publisher(&model_service(n), 0))
                    .collect::<Result<_, _>>()?
            } else {
                Vec::new()
            },
            last_ack: None,
            summaries_seen: BTreeSet::new(),
            last_models: vec![None; config.stages],
        })
    }

    /// Publishes what arrives until SIGTERM/SIGINT or `stop`.
    pub(crate) fn run(&mut self, bus: &Bus, stop: &Stop, counts: &Counts) -> Result<()> {
        let mut synced_at: Option<Instant> = None;
        while !stop.is_set() {
            if synced_at.is_none_or(|t| t.elapsed() >= SYNC_EVERY) {
                self.ask_for_state();
                synced_at = Some(Instant::now());
            }
            match self.rx.recv_timeout(Duration::from_millis(100)) {
                Ok(a) => {
                    self.publish(a, counts)?;
                    while let Ok(a) = self.rx.try_recv() {
                        self.publish(a, counts)?;
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(anyhow!("the Zenoh subscribers closed"));
                }
            }
            self.serve_joiners()?;
            if terminated(bus.sleep(Duration::ZERO))? {
                return Ok(());
            }
        }
        Ok(())
    }

    /// Asks every exporter for its kept state; the replies arrive as data.
    fn ask_for_state(&self) {
        for (service, stage, k) in &self.state_keys {
            let (service, stage, to) = (*service, *stage, self.tx.clone());
            // A model query says which model this side has (no reply when it is current).
            let known = match service {
                Service::Models => self.last_models[stage].map(|id| id.to_vec()),
                _ => None,
            };
            let mut get = self.session.get(k.clone());
            if let Some(id) = known {
                get = get.payload(id);
            }
            let asked = get
                .callback(move |reply| {
                    if let Ok(sample) = reply.result() {
                        let bytes = sample.payload().to_bytes().into_owned();
                        let _ = to.send(Arrival {
                            service,
                            stage,
                            bytes,
                        });
                    }
                })
                .timeout(SYNC_EVERY)
                .wait();
            if let Err(e) = asked {
                tracing::debug!(key = %k, error = %e, "state query not sent");
            }
        }
    }

    /// Checks `a` and publishes it unless it is what was published last (acks, models)
    /// or a summary already published.
    fn publish(&mut self, a: Arrival, counts: &Counts) -> Result<()> {
        let refused = |why: String| {
            counts.refused();
            tracing::warn!(service = %a.service, stage = a.stage, error = %why, "refused a payload from Zenoh");
        };
        match a.service {
            Service::Transitions => match decode::<Transition>(&a.bytes) {
                Ok(t) => {
                    if let Some(p) = &self.transitions {
                        p.send_raw(t)?;
                        counts.inward(1);
                    }
                }
                Err(why) => refused(why),
            },
            Service::Acks => match decode::<Ack>(&a.bytes) {
                Ok(ack) if self.last_ack != Some(ack) => {
                    if let Some(p) = &self.acks {
                        p.send_raw(ack)?;
                        self.last_ack = Some(ack);
                        counts.inward(1);
                    }
                }
                Ok(_) => {}
                Err(why) => refused(why),
            },
            Service::Episodes => match decode::<EpisodeSummary>(&a.bytes) {
                Ok(s) => {
                    let new = self
                        .summaries_seen
                        .insert((s.header.source, s.header.episode));
                    if let (true, Some(p)) = (new, &self.episodes) {
                        p.send_raw(s)?;
                        counts.inward(1);
                    }
                }
                Err(why) => refused(why),
            },
            Service::Models => match model_from_bytes(&a.bytes) {
                Ok((h, model)) => {
                    let id = Some(model_id(&h));
                    let stage = h.header.stage as usize;
                    if stage != a.stage {
                        refused(format!(
                            "a model of stage {stage} came on the key of stage {}",
                            a.stage
                        ));
                    } else if let Some(p) = self.models.get(stage)
                        && self.last_models[stage] != id
                    {
                        p.send_raw(h, model)?;
                        self.last_models[stage] = id;
                        counts.inward(1);
                    }
                }
                Err(why) => refused(why),
            },
            Service::Plans => {}
        }
        Ok(())
    }

    fn serve_joiners(&self) -> Result<()> {
        if let Some(p) = &self.acks {
            p.serve_joiners()?;
        }
        if let Some(p) = &self.episodes {
            p.serve_joiners()?;
        }
        for p in &self.models {
            p.serve_joiners()?;
        }
        Ok(())
    }
}
