//! Transitions that are never lost: the sender keeps every message until an [`Ack`]
//! covers its seq and re-sends the rest when a (restarted) receiver announces itself;
//! the receiver drops duplicates and acknowledges what it has stored durably.

use crate::{Bus, BusError, Publisher, Subscriber};
use iceoryx2::prelude::ZeroCopySend;
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};
#[allow(unused_imports)]
use tasklevel_msgs::MAX_ACK_SOURCES;
use tasklevel_msgs::{Ack, Header, Message, SourceAck};

/// Sends `T` on a lossless service and keeps each message until it is acknowledged.
pub struct ReliableSender<T: Message + ZeroCopySend> {
    publisher: Publisher<T>,
    acks: Subscriber<Ack>,
    unacked: VecDeque<T>,
    source: u32,
    durable_seq: Option<u64>,
    resent: u64,
}

impl<T: Message + ZeroCopySend> std::fmt::Debug for ReliableSender<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReliableSender")
            .field("publisher", &self.publisher)
            .field("unacked", &self.unacked.len())
            .field("durable_seq", &self.durable_seq)
            .finish()
    }
}

impl<T: Message + ZeroCopySend> ReliableSender<T> {
    /// Opens the data service and the ack service.
    pub fn create(
        bus: &Bus,
        service: &str,
        ack_service: &str,
        source: u32,
    ) -> Result<Self, BusError> {
        Ok(Self {
            publisher: bus.lossless_publisher(service, source)?,
            acks: bus.latest_subscriber(ack_service)?,
            unacked: VecDeque::new(),
            source,
            durable_seq: None,
            resent: 0,
        })
    }

    /// Waits up to `timeout` for the receiver's latest ack and continues numbering after
    /// what it has stored of this source (so a restarted sender's new messages are not
    /// taken for duplicates). Returns the next seq.
    pub fn resume(&mut self, bus: &Bus, timeout: Duration) -> Result<u64, BusError> {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Some(ack) =
                self.acks
                    .recv_timeout(bus, timeout - start.elapsed(), Default::default())?
            {
                if let Some(s) = ack.for_source(self.source) {
                    self.durable_seq = Some(s.durable_seq);
                    self.publisher.set_next_seq(s.durable_seq + 1);
                }
                break;
            }
        }
        Ok(self.publisher.next_seq())
    }

    /// The ready handshake with the receiver (see [`Publisher::wait_for_subscribers`]).
    pub fn wait_for_receiver(&self, bus: &Bus, timeout: Duration) -> Result<(), BusError> {
        self.publisher.wait_for_subscribers(bus, 1, timeout)
    }

    /// Stamps, sends and keeps `msg`. Returns its seq.
    pub fn send(&mut self, msg: T) -> Result<u64, BusError> {
        self.poll()?;
        let seq = self.publisher.send(msg)?;
        let mut kept = msg;
        {
            let h: &mut Header = kept.header_mut();
            h.seq = seq;
            h.source = self.source;
        }
        self.unacked.push_back(kept);
        Ok(seq)
    }

    /// Processes acks and re-sends everything unacknowledged if a receiver (re)joined.
    pub fn poll(&mut self) -> Result<(), BusError> {
        while let Some(ack) = self.acks.try_recv()? {
            if let Some(s) = ack.for_source(self.source) {
                self.durable_seq = Some(
                    self.durable_seq
                        .map_or(s.durable_seq, |d| d.max(s.durable_seq)),
                );
            }
        }
        if let Some(d) = self.durable_seq {
            while self.unacked.front().is_some_and(|m| m.header().seq <= d) {
                self.unacked.pop_front();
            }
        }
        if self.publisher.take_new_subscribers() && !self.unacked.is_empty() {
            self.resend_all()?;
        }
        Ok(())
    }

    /// Re-sends every unacknowledged message, oldest first.
    pub fn resend_all(&mut self) -> Result<(), BusError> {
        tracing::info!(
            count = self.unacked.len(),
            "re-sending unacknowledged messages"
        );
        for m in &self.unacked {
            self.publisher.send_raw(*m)?;
            self.resent += 1;
        }
        Ok(())
    }

    /// Waits until every message sent so far is acknowledged, re-sending to receivers that
    /// join meanwhile.
    pub fn wait_all_acked(&mut self, bus: &Bus, timeout: Duration) -> Result<(), BusError> {
        let start = Instant::now();
        loop {
            self.poll()?;
            if self.unacked.is_empty() {
                return Ok(());
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(BusError::Timeout(
                    timeout,
                    format!("acks of {} message(s)", self.unacked.len()),
                ));
            }
            bus.wait_any(
                &[self.acks.listener(), self.publisher.ready_listener()],
                left.min(Duration::from_millis(200)),
            )?;
            self.acks.clear_events();
        }
    }

    /// Messages not yet acknowledged.
    pub fn unacked(&self) -> usize {
        self.unacked.len()
    }

    /// Highest seq the receiver reported durable.
    pub fn durable_seq(&self) -> Option<u64> {
        self.durable_seq
    }

    /// Messages re-sent so far.
    pub fn resent(&self) -> u64 {
        self.resent
    }

    /// The seq the next message gets.
    pub fn next_seq(&self) -> u64 {
        self.publisher.next_seq()
    }

    /// The ack listener, to wait on together with other events.
    pub fn ack_listener(&self) -> &iceoryx2::port::listener::Listener<crate::Svc> {
        self.acks.listener()
    }
}

/// What [`AckTracker::accept`] decided about an incoming message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrival {
    /// Next in order: store it.
    New,
    /// Seen before (a re-send): ignore it.
    Duplicate,
    /// Newer than expected: messages in between are missing (store it; they may come).
    Gap { expected: u64 },
}

#[derive(Debug, Clone, Copy, Default)]
struct SourceProgress {
    /// All seqs ≤ this are stored (None: nothing yet).
    durable: Option<u64>,
    /// Highest seq stored.
    highest: Option<u64>,
    stored: u64,
}

/// The receiver side: duplicate detection per source and the ack to publish.
#[derive(Debug, Default, Clone)]
pub struct AckTracker {
    sources: BTreeMap<u32, SourceProgress>,
}

impl AckTracker {
    /// Nothing stored yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Rebuilds the tracker from the headers of everything already stored (after a
    /// restart, from the durable log).
    pub fn from_stored<'a>(headers: impl IntoIterator<Item = &'a Header>) -> Self {
        let mut t = Self::new();
        for h in headers {
            if t.accept(h) != Arrival::Duplicate {
                t.mark_stored(h);
            }
        }
        t
    }

    /// Classifies an incoming message by its header. Does not record it: call
    /// [`mark_stored`](Self::mark_stored) once it is durable.
    pub fn accept(&self, h: &Header) -> Arrival {
        let p = self.sources.get(&h.source).copied().unwrap_or_default();
        let expected = p.highest.map_or(0, |s| s + 1);
        if p.highest.is_some_and(|hi| h.seq <= hi) {
            Arrival::Duplicate
        } else if h.seq == expected {
            Arrival::New
        } else {
            Arrival::Gap { expected }
        }
    }

    /// Records that the message with header `h` is durably stored.
    pub fn mark_stored(&mut self, h: &Header) {
        let p = self.sources.entry(h.source).or_default();
        p.highest = Some(p.highest.map_or(h.seq, |s| s.max(h.seq)));
        p.stored += 1;
        // Durable means everything up to here arrived; a gap (e.g. a sender that resumed
        // numbering after a restart) moves it forward too, since the earlier seqs will
        // never come from that sender again.
        p.durable = p.highest;
    }

    /// Transitions stored of `source`.
    pub fn stored(&self, source: u32) -> u64 {
        self.sources.get(&source).map_or(0, |p| p.stored)
    }

    /// The ack reporting every source (the first [`MAX_ACK_SOURCES`] by source id).
    pub fn ack(&self) -> Ack {
        let mut ack = Ack::default();
        for (slot, (source, p)) in ack.sources.iter_mut().zip(self.sources.iter()) {
            if let Some(d) = p.durable {
                *slot = SourceAck {
                    source: *source,
                    used: 1,
                    reserved: [0; 3],
                    durable_seq: d,
                    stored: p.stored,
                };
            }
        }
        ack
    }
}
