//! Local bus → Zenoh: the exported streams (transitions, acks, episode summaries, model
//! updates) are put on their key expressions as they arrive. What a (re)started
//! importer must get at once (the last ack, every summary, each stage's last model) is
//! also kept and answered on `<key>/state`.

use crate::config::{Service, TunnelConfig, key};
use crate::link::{model_id, model_to_bytes};
use crate::{Counts, StateQueryable, Stop};
use anyhow::{Result, anyhow};
use std::collections::VecDeque;
use std::time::Duration;
use tasklevel_bus::{BlobSubscriber, Bus, BusError, EventListener, Subscriber, ZeroCopySend};
use tasklevel_msgs::model_service;
use tasklevel_msgs::wire::{Wire, to_bytes};
use tasklevel_msgs::{ACKS, Ack, EPISODES, EpisodeSummary, TRANSITIONS, Transition};
use zenoh::Wait;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;

/// One exported typed stream: the local subscriber and the Zenoh publisher.
struct Stream<T: Wire + ZeroCopySend> {
    sub: Subscriber<T>,
    publisher: Publisher<'static>,
}

impl<T: Wire + ZeroCopySend> Stream<T> {
    fn open(session: &zenoh::Session, sub: Subscriber<T>, key: String) -> Result<Self> {
        Ok(Self {
            sub,
            publisher: publisher(session, key)?,
        })
    }

    /// Puts every message waiting; `keep` sees each first.
    fn forward(&mut self, counts: &Counts, mut keep: impl FnMut(&T)) -> Result<()> {
        while let Some(m) = self.sub.try_recv()? {
            keep(&m);
            self.publisher
                .put(to_bytes(&m))
                .wait()
                .map_err(|e| anyhow!("Zenoh put on {}: {e}", self.publisher.key_expr()))?;
            counts.out(1);
        }
        Ok(())
    }
}

/// A model service: the local subscriber, the Zenoh publisher, the state queryable and
/// the last update's bytes.
struct ModelStream {
    sub: BlobSubscriber,
    publisher: Publisher<'static>,
    state: StateQueryable,
    /// The last update: its [`model_id`] and its bytes on the wire.
    last: Option<([u8; 12], Vec<u8>)>,
}

/// The exported streams and what late importers are answered.
pub(crate) struct Outbound {
    transitions: Option<Stream<Transition>>,
    acks: Option<(Stream<Ack>, StateQueryable)>,
    episodes: Option<(Stream<EpisodeSummary>, StateQueryable)>,
    models: Vec<ModelStream>,
    last_ack: Option<Ack>,
    /// The last [`STATE_SUMMARIES`] summaries, oldest first.
    summaries: VecDeque<EpisodeSummary>,
}

/// Summaries a state query is answered with: many more than finish during a link outage
/// of a minute (a lock-step simulator waits for its plans meanwhile), and a bounded
/// answer however long the run.
const STATE_SUMMARIES: usize = 64;

/// A Zenoh publisher on `key` that waits rather than drops when the link is congested
/// (the exported streams are lossless or must not lose their last value).
fn publisher(session: &zenoh::Session, key: String) -> Result<Publisher<'static>> {
    session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("declaring the Zenoh publisher {key}: {e}"))
}

fn state_queryable(session: &zenoh::Session, run: &str, what: &str) -> Result<StateQueryable> {
    let k = key(run, &format!("{what}/state"));
    session
        .declare_queryable(k.clone())
        .wait()
        .map_err(|e| anyhow!("declaring the Zenoh queryable {k}: {e}"))
}

impl Outbound {
    /// Opens the local subscribers and the Zenoh publishers of `config.export`.
    pub(crate) fn open(bus: &Bus, session: &zenoh::Session, config: &TunnelConfig) -> Result<Self> {
        let run = config.run.as_str();
        let exports = |s: Service| config.export.contains(&s);
        let transitions = if exports(Service::Transitions) {
            let sub = bus.lossless_subscriber::<Transition>(TRANSITIONS)?;
            Some(Stream::open(session, sub, key(run, "transitions"))?)
        } else {
            None
        };
        let acks = if exports(Service::Acks) {
            let sub = bus.latest_subscriber::<Ack>(ACKS)?;
            Some((
                Stream::open(session, sub, key(run, "acks"))?,
                state_queryable(session, run, "acks")?,
            ))
        } else {
            None
        };
        let episodes = if exports(Service::Episodes) {
            let sub = bus.replaying_subscriber::<EpisodeSummary>(EPISODES)?;
            Some((
                Stream::open(session, sub, key(run, "episodes"))?,
                state_queryable(session, run, "episodes")?,
            ))
        } else {
            None
        };
        let mut models = Vec::new();
        if exports(Service::Models) {
            for n in 0..config.stages {
                let what = format!("models/{n}");
                models.push(ModelStream {
                    sub: bus.blob_subscriber(&model_service(n))?,
                    publisher: publisher(session, key(run, &what))?,
                    state: state_queryable(session, run, &what)?,
                    last: None,
                });
            }
        }
        Ok(Self {
            transitions,
            acks,
            episodes,
            models,
            last_ack: None,
            summaries: VecDeque::new(),
        })
    }

    fn listeners(&self) -> Vec<&EventListener> {
        let mut l = Vec::new();
        if let Some(s) = &self.transitions {
            l.push(s.sub.listener());
        }
        if let Some((s, _)) = &self.acks {
            l.push(s.sub.listener());
        }
        if let Some((s, _)) = &self.episodes {
            l.push(s.sub.listener());
        }
        for m in &self.models {
            l.push(m.sub.listener());
        }
        l
    }

    /// Forwards until SIGTERM/SIGINT or `stop`.
    pub(crate) fn run(&mut self, bus: &Bus, stop: &Stop, counts: &Counts) -> Result<()> {
        while !stop.is_set() {
            let woke = {
                let listeners = self.listeners();
                bus.wait_any(&listeners, Duration::from_millis(100))
            };
            match woke {
                Ok(_) => {}
                Err(BusError::Terminated) => {
                    // What the local publishers sent before the stop still goes out (the
                    // launcher stops a host once its simulator sent the last summary).
                    return self.forward(counts);
                }
                Err(e) => return Err(e.into()),
            }
            self.forward(counts)?;
            self.answer_state_queries();
        }
        Ok(())
    }

    fn forward(&mut self, counts: &Counts) -> Result<()> {
        if let Some(s) = &mut self.transitions {
            s.sub.clear_events();
            s.forward(counts, |_| {})?;
        }
        if let Some((s, _)) = &mut self.acks {
            s.sub.clear_events();
            let last = &mut self.last_ack;
            s.forward(counts, |a| *last = Some(*a))?;
        }
        if let Some((s, _)) = &mut self.episodes {
            s.sub.clear_events();
            let kept = &mut self.summaries;
            s.forward(counts, |e| {
                if kept.len() == STATE_SUMMARIES {
                    kept.pop_front();
                }
                kept.push_back(*e);
            })?;
        }
        for m in &mut self.models {
            m.sub.clear_events();
            while let Some((id, bytes)) = m
                .sub
                .try_recv_with(|h, model| (model_id(h), model_to_bytes(h, model)))?
            {
                m.publisher
                    .put(bytes.clone())
                    .wait()
                    .map_err(|e| anyhow!("Zenoh put on {}: {e}", m.publisher.key_expr()))?;
                m.last = Some((id, bytes));
                counts.out(1);
            }
        }
        Ok(())
    }

    /// Answers `<key>/state` queries with what was kept (a failed reply only means the
    /// importer went away). A model query carries the importer's model id: an equal
    /// one gets no reply (models are large; acks and summaries are not).
    fn answer_state_queries(&self) {
        fn answer(q: &StateQueryable, values: impl Fn(&zenoh::query::Query) -> Vec<Vec<u8>>) {
            while let Ok(Some(query)) = q.try_recv() {
                for v in values(&query) {
                    if let Err(e) = query.reply(query.key_expr().clone(), v).wait() {
                        tracing::debug!(key = %query.key_expr(), error = %e, "state reply failed");
                    }
                }
            }
        }
        if let Some((_, q)) = &self.acks {
            answer(q, |_| self.last_ack.iter().map(to_bytes).collect());
        }
        if let Some((_, q)) = &self.episodes {
            answer(q, |_| self.summaries.iter().map(to_bytes).collect());
        }
        for m in &self.models {
            answer(&m.state, |query| {
                let known = query.payload().map(|p| p.to_bytes().into_owned());
                match &m.last {
                    Some((id, _)) if known.as_deref() == Some(&id[..]) => Vec::new(),
                    Some((_, bytes)) => vec![bytes.clone()],
                    None => Vec::new(),
                }
            });
        }
    }
}
