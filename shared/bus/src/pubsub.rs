//! Typed publish-subscribe with a paired event service for data arrival and a ready
//! service for the start-up handshake.
//!
//! Each data service `S` comes with two event services: `S/data` (the publisher notifies
//! after every send, the subscriber sleeps on it) and `S/ready` (a new subscriber
//! announces itself once its port and listener exist, so a publisher can wait for it
//! before its first real sample and re-send what was not acknowledged).

use crate::node::{OwnedListener, drain, recv_until, serve_joiners, stamp, take_joiners};
use crate::{Bus, BusError, Svc, WaitMode};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use std::time::Duration;
use tasklevel_msgs::{
    LATEST_BUFFER, LATEST_HISTORY, LOSSLESS_BUFFER, MAX_PORTS, Message, REPLAY_HISTORY,
};

/// Delivery guarantee of a stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Qos {
    /// Never overwrite: a publisher waits while a subscriber's buffer is full.
    Lossless,
    /// Lossless, and late joiners get the last [`REPLAY_HISTORY`] samples.
    Replaying,
    /// Keep the newest: overwrite the oldest when full; late joiners get the last value.
    Latest,
}

/// How long a lossless publisher retries a full subscriber before giving up on it (the
/// ack protocol re-sends later). Keeps a stuck or dying peer from blocking us forever.
const BLOCKED_SUBSCRIBER_GIVE_UP: Duration = Duration::from_secs(2);

fn open_service<T: Message + ZeroCopySend>(
    bus: &Bus,
    name: &str,
    qos: Qos,
) -> Result<PortFactory<Svc, T, ()>, BusError> {
    let builder = bus
        .node()
        .service_builder(&Bus::service_name(name)?)
        .publish_subscribe::<T>()
        .max_publishers(MAX_PORTS)
        .max_subscribers(MAX_PORTS)
        .max_nodes(MAX_PORTS);
    let builder = match qos {
        Qos::Lossless => builder
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(LOSSLESS_BUFFER)
            .history_size(0),
        Qos::Replaying => builder
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(LOSSLESS_BUFFER)
            .history_size(REPLAY_HISTORY),
        Qos::Latest => builder
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(LATEST_BUFFER)
            .history_size(LATEST_HISTORY),
    };
    builder
        .open_or_create()
        .map_err(|e| BusError::ipc("publish_subscribe open_or_create", name, e))
}

/// Typed publisher of `T`. Stamps `header.seq` (strictly increasing) and `header.source`.
pub struct Publisher<T: Message + ZeroCopySend> {
    name: String,
    service: PortFactory<Svc, T, ()>,
    port: iceoryx2::port::publisher::Publisher<Svc, T, ()>,
    data: Notifier<Svc>,
    ready: Listener<Svc>,
    source: u32,
    next_seq: u64,
    qos: Qos,
    /// Sends that reached fewer subscribers than exist and were repeated.
    redelivered: std::cell::Cell<u64>,
}

/// How often a lossless send is repeated when it reached fewer subscribers than exist
/// (iceoryx2 drops a sample silently when a receiver's used-chunk list is momentarily
/// full, even with `RetryUntilDelivered`).
const SHORT_DELIVERY_RETRIES: u32 = 10_000;

impl<T: Message + ZeroCopySend> std::fmt::Debug for Publisher<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher")
            .field("service", &self.name)
            .field("source", &self.source)
            .field("next_seq", &self.next_seq)
            .finish()
    }
}

impl<T: Message + ZeroCopySend> Publisher<T> {
    pub(crate) fn create(bus: &Bus, name: &str, qos: Qos, source: u32) -> Result<Self, BusError> {
        let service = open_service::<T>(bus, name, qos)?;
        let builder = service.publisher_builder().max_loaned_samples(4);
        let port = match qos {
            Qos::Lossless | Qos::Replaying => builder
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(|info: &iceoryx2::port::BackpressureInfo| {
                    if info.elapsed_time > BLOCKED_SUBSCRIBER_GIVE_UP {
                        iceoryx2::port::BackpressureAction::DiscardData
                    } else {
                        std::thread::yield_now();
                        iceoryx2::port::BackpressureAction::Retry
                    }
                })
                .create(),
            Qos::Latest => builder
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create(),
        }
        .map_err(|e| BusError::ipc("publisher create", name, e))?;
        let data = bus.event_notifier(name, "data")?;
        let ready = bus.event_listener(name, "ready")?;
        Ok(Self {
            name: name.to_string(),
            service,
            port,
            data,
            ready,
            source,
            next_seq: 0,
            qos,
            redelivered: std::cell::Cell::new(0),
        })
    }

    /// Number of lossless sends that had to be repeated because a subscriber missed them.
    pub fn redelivered(&self) -> u64 {
        self.redelivered.get()
    }

    /// The seq the next [`send`](Self::send) will stamp.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Continue numbering at `seq` (e.g. after a restart, from the learner's ack).
    pub fn set_next_seq(&mut self, seq: u64) {
        self.next_seq = seq;
    }

    /// Stamps seq and source, checks the payload against the contract, sends it and
    /// wakes the subscribers. Returns the seq used.
    pub fn send(&mut self, mut msg: T) -> Result<u64, BusError> {
        let seq = self.next_seq;
        stamp(&mut msg, seq, self.source)?;
        self.send_raw(msg)?;
        self.next_seq += 1;
        Ok(seq)
    }

    /// Sends `msg` exactly as given: no stamping, no validation. For re-sending a kept
    /// message and for tests that must put a malformed payload on the wire.
    pub fn send_raw(&self, msg: T) -> Result<(), BusError> {
        let mut delivered = self
            .port
            .send_copy(msg)
            .map_err(|e| BusError::ipc("send", &self.name, e))?;
        if self.qos != Qos::Latest {
            let mut tries = 0;
            while delivered < self.subscriber_count() && tries < SHORT_DELIVERY_RETRIES {
                // Receivers drop the duplicate this makes for those that did get it.
                self.data
                    .notify()
                    .map_err(|e| BusError::ipc("notify", &self.name, e))?;
                std::thread::yield_now();
                delivered = self
                    .port
                    .send_copy(msg)
                    .map_err(|e| BusError::ipc("send", &self.name, e))?;
                tries += 1;
            }
            if tries > 0 {
                self.redelivered.set(self.redelivered.get() + 1);
            }
        }
        self.data
            .notify()
            .map_err(|e| BusError::ipc("notify", &self.name, e))?;
        Ok(())
    }

    /// Number of subscribers the service currently has.
    pub fn subscriber_count(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// The ready handshake: waits until at least `n` subscribers exist, so that the
    /// first real sample is not dropped on the way to a subscriber still connecting.
    pub fn wait_for_subscribers(
        &self,
        bus: &Bus,
        n: usize,
        timeout: Duration,
    ) -> Result<(), BusError> {
        let what = format!("{n} subscriber(s) of {}", self.name);
        bus.wait_until(
            &[&self.ready],
            timeout,
            Duration::from_millis(50),
            &what,
            || Ok((self.subscriber_count() >= n).then_some(())),
        )?;
        // Those announcements are answered by this wait; a later one is a new joiner.
        drain(&self.ready);
        Ok(())
    }

    /// True when a subscriber announced itself since the last call (then, for example,
    /// re-send what it may have missed).
    pub fn take_new_subscribers(&self) -> bool {
        take_joiners(&self.ready)
    }

    /// The ready listener, to wait on together with other events.
    pub fn ready_listener(&self) -> &Listener<Svc> {
        &self.ready
    }

    /// Connects subscribers that announced themselves since the last call and hands them
    /// the history (the last value of a latest-value stream) at once, instead of at the
    /// next send. Call it from the owner's wait loop. Returns whether any joined.
    pub fn serve_joiners(&self) -> Result<bool, BusError> {
        serve_joiners(&self.name, &self.ready, &self.port, &self.data)
    }
}

/// Counters of a subscriber.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SubscriberStats {
    /// Payloads that passed validation.
    pub accepted: u64,
    /// Payloads that failed validation and were dropped.
    pub rejected: u64,
    /// Why the last rejected payload was rejected.
    pub last_rejection: Option<String>,
}

/// Typed subscriber of `T`. Every payload is validated; bad ones are counted and dropped.
pub struct Subscriber<T: Message + ZeroCopySend> {
    name: String,
    port: iceoryx2::port::subscriber::Subscriber<Svc, T, ()>,
    data: OwnedListener,
    _announce: Notifier<Svc>,
    stats: SubscriberStats,
}

impl<T: Message + ZeroCopySend> std::fmt::Debug for Subscriber<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subscriber")
            .field("service", &self.name)
            .field("stats", &self.stats)
            .finish()
    }
}

impl<T: Message + ZeroCopySend> Subscriber<T> {
    pub(crate) fn create(bus: &Bus, name: &str, qos: Qos) -> Result<Self, BusError> {
        let service = open_service::<T>(bus, name, qos)?;
        let port = service
            .subscriber_builder()
            .create()
            .map_err(|e| BusError::ipc("subscriber create", name, e))?;
        let data = bus.owned_listener(name, "data")?;
        // Port and listener exist: now announce, so nothing sent after this is missed.
        let announce = bus.announce(name)?;
        Ok(Self {
            name: name.to_string(),
            port,
            data,
            _announce: announce,
            stats: SubscriberStats::default(),
        })
    }

    /// Takes the next valid payload, if one is waiting. Invalid ones are counted, logged
    /// and skipped.
    pub fn try_recv(&mut self) -> Result<Option<T>, BusError> {
        loop {
            let sample = self
                .port
                .receive()
                .map_err(|e| BusError::ipc("receive", &self.name, e))?;
            let Some(sample) = sample else {
                return Ok(None);
            };
            let msg = *sample.payload();
            drop(sample);
            match msg.validate() {
                Ok(()) => {
                    self.stats.accepted += 1;
                    return Ok(Some(msg));
                }
                Err(e) => {
                    self.stats.rejected += 1;
                    tracing::warn!(service = %self.name, message = T::NAME, error = %e, "rejected payload");
                    self.stats.last_rejection = Some(e.to_string());
                }
            }
        }
    }

    /// Waits up to `timeout` for the next valid payload.
    pub fn recv_timeout(
        &mut self,
        bus: &Bus,
        timeout: Duration,
        mode: WaitMode,
    ) -> Result<Option<T>, BusError> {
        recv_until(bus, self, timeout, mode, Self::try_recv, |s| &s.data)
    }

    /// Drains the data listener (after a multi-listener wait woke on it).
    pub fn clear_events(&self) {
        drain(self.data.listener());
    }

    /// The data listener, to wait on together with other events ([`Bus::wait_any`]).
    pub fn listener(&self) -> &Listener<Svc> {
        self.data.listener()
    }

    /// Accepted / rejected counters.
    pub fn stats(&self) -> &SubscriberStats {
        &self.stats
    }
}

impl Bus {
    /// A publisher of a stream that must not drop (transitions).
    pub fn lossless_publisher<T: Message + ZeroCopySend>(
        &self,
        service: &str,
        source: u32,
    ) -> Result<Publisher<T>, BusError> {
        Publisher::create(self, service, Qos::Lossless, source)
    }

    /// A subscriber of a lossless stream.
    pub fn lossless_subscriber<T: Message + ZeroCopySend>(
        &self,
        service: &str,
    ) -> Result<Subscriber<T>, BusError> {
        Subscriber::create(self, service, Qos::Lossless)
    }

    /// A publisher of a lossless stream whose last few samples late joiners get
    /// (episode summaries). Call [`Publisher::serve_joiners`] while idle.
    pub fn replaying_publisher<T: Message + ZeroCopySend>(
        &self,
        service: &str,
        source: u32,
    ) -> Result<Publisher<T>, BusError> {
        Publisher::create(self, service, Qos::Replaying, source)
    }

    /// A subscriber of a replaying lossless stream: on joining it gets the last few
    /// samples of every live publisher.
    pub fn replaying_subscriber<T: Message + ZeroCopySend>(
        &self,
        service: &str,
    ) -> Result<Subscriber<T>, BusError> {
        Subscriber::create(self, service, Qos::Replaying)
    }

    /// A publisher of a latest-value stream (acks, stage states).
    pub fn latest_publisher<T: Message + ZeroCopySend>(
        &self,
        service: &str,
        source: u32,
    ) -> Result<Publisher<T>, BusError> {
        Publisher::create(self, service, Qos::Latest, source)
    }

    /// A subscriber of a latest-value stream; it gets the last value at once.
    pub fn latest_subscriber<T: Message + ZeroCopySend>(
        &self,
        service: &str,
    ) -> Result<Subscriber<T>, BusError> {
        Subscriber::create(self, service, Qos::Latest)
    }

    /// Sleeps until any of `listeners` is notified or `timeout` passes. The caller then
    /// drains the ports it owns (`try_recv` until `None`, `clear_events`).
    pub fn wait_any(
        &self,
        listeners: &[&iceoryx2::port::listener::Listener<Svc>],
        timeout: Duration,
    ) -> Result<crate::Wake, BusError> {
        self.wait_on(listeners, timeout)
    }
}
