//! Transitions that are never lost: the sender keeps every message until an [`Ack`]
//! covers its seq and re-sends the rest when a (restarted) receiver announces itself;
//! the receiver drops duplicates and acknowledges what it has stored durably.

use crate::{Bus, BusError, Publisher, Subscriber};
use iceoryx2::prelude::ZeroCopySend;
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::{Duration, Instant};
#[allow(unused_imports)] // named in docs
use tasklevel_msgs::MAX_ACK_SOURCES;
use tasklevel_msgs::{Ack, Header, MAX_STAGES, Message, SourceAck};

/// Sends `T` on a lossless service and keeps each message until it is acknowledged.
pub struct ReliableSender<T: Message + ZeroCopySend> {
    publisher: Publisher<T>,
    acks: Subscriber<Ack>,
    unacked: VecDeque<T>,
    source: u32,
    durable_seq: Option<u64>,
    /// Rejections the receiver reported for this source (each logged once).
    rejected: u64,
    /// What the receiver had of this source when [`resume`](Self::resume) asked.
    resumed: Option<SourceAck>,
    resent: u64,
    /// When the oldest unacked message last made progress (sent, acked or re-sent).
    last_progress: Instant,
}

/// Re-send everything unacknowledged when no ack progress was seen for this long (a
/// message dropped on the way, e.g. by a receiver that was stuck).
const RESEND_AFTER: Duration = Duration::from_secs(1);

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
            rejected: 0,
            resumed: None,
            resent: 0,
            last_progress: Instant::now(),
        })
    }

    /// Waits up to `timeout` for the receiver's latest ack and continues numbering after
    /// what it has stored of this source (so a restarted sender's new messages are not
    /// taken for duplicates). Returns the next seq.
    pub fn resume(&mut self, bus: &Bus, timeout: Duration) -> Result<u64, BusError> {
        let start = Instant::now();
        // Keep reading until an ack that reports this source arrives: the first one may
        // be older than the receiver's current state, or not know this source yet.
        while let Some(left) = timeout.checked_sub(start.elapsed()) {
            let Some(ack) = self.acks.recv_timeout(bus, left, Default::default())? else {
                break;
            };
            if let Some(s) = ack.for_source(self.source) {
                self.durable_seq = Some(s.durable_seq);
                self.rejected = s.rejected;
                self.resumed = Some(*s);
                self.publisher.set_next_seq(s.durable_seq + 1);
                break;
            }
        }
        Ok(self.publisher.next_seq())
    }

    /// The receiver's progress with this source as [`resume`](Self::resume) found it
    /// (`None`: it had nothing of this source, or no ack came).
    pub fn resumed(&self) -> Option<&SourceAck> {
        self.resumed.as_ref()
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
                if s.rejected > self.rejected {
                    tracing::warn!(
                        source = self.source,
                        seq = s.last_rejected_seq,
                        rejected = s.rejected,
                        reason = s.rejected_reason(),
                        "the receiver rejected a message: it is dropped, not re-sent"
                    );
                    self.rejected = s.rejected;
                }
            }
        }
        if let Some(d) = self.durable_seq {
            while self.unacked.front().is_some_and(|m| m.header().seq <= d) {
                self.unacked.pop_front();
                self.last_progress = Instant::now();
            }
        }
        if self.unacked.is_empty() {
            self.last_progress = Instant::now();
        }
        let joined = self.publisher.take_new_subscribers();
        if !self.unacked.is_empty() && (joined || self.last_progress.elapsed() > RESEND_AFTER) {
            self.resend_all()?;
            self.last_progress = Instant::now();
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

    /// Messages of this source the receiver reported rejected (dropped, not re-sent).
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Messages re-sent so far (after a stall or a receiver restart).
    pub fn resent(&self) -> u64 {
        self.resent
    }

    /// Sends repeated at once because a subscriber missed them.
    pub fn redelivered(&self) -> u64 {
        self.publisher.redelivered()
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
    Gap {
        /// The seq that was due next from this source (the first one missing).
        expected: u64,
    },
}

#[derive(Debug, Clone, Default)]
struct SourceProgress {
    /// All seqs ≤ this are stored (None: not even seq 0).
    durable: Option<u64>,
    /// Settled (stored or rejected) seqs beyond `durable` (arrived after a gap).
    ahead: BTreeSet<u64>,
    stored: u64,
    stored_per_stage: [u64; MAX_STAGES],
    /// (episode, stage) of the latest stored message.
    last_stored: Option<(u64, u32)>,
    rejected: u64,
    /// The latest rejection: seq and reason.
    last_rejected: Option<(u64, String)>,
}

impl SourceProgress {
    fn next_expected(&self) -> u64 {
        self.durable.map_or(0, |d| d + 1)
    }
}

/// The receiver side: duplicate detection per source and the ack to publish. Durable
/// means contiguous: an ack never covers a seq that has not arrived, so the sender keeps
/// (and re-sends) whatever a gap lost.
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
        let Some(p) = self.sources.get(&h.source) else {
            return if h.seq == 0 {
                Arrival::New
            } else {
                Arrival::Gap { expected: 0 }
            };
        };
        let expected = p.next_expected();
        if h.seq < expected || p.ahead.contains(&h.seq) {
            Arrival::Duplicate
        } else if h.seq == expected {
            Arrival::New
        } else {
            Arrival::Gap { expected }
        }
    }

    /// Records that the message with header `h` is durably stored.
    pub fn mark_stored(&mut self, h: &Header) {
        if let Some(p) = self.settle(h) {
            p.stored += 1;
            if let Some(c) = p.stored_per_stage.get_mut(h.stage as usize) {
                *c += 1;
            }
            let at = (h.episode, h.stage);
            if p.last_stored.is_none_or(|l| at > l) {
                p.last_stored = Some(at);
            }
        }
    }

    /// Records that the message with header `h` was refused for `why` (and that the
    /// refusal is durably recorded): the ack covers it like a stored one, so the sender
    /// drops it, and reports the rejection.
    pub fn mark_rejected(&mut self, h: &Header, why: &str) {
        if let Some(p) = self.settle(h) {
            p.rejected += 1;
            if p.last_rejected
                .as_ref()
                .is_none_or(|(seq, _)| h.seq >= *seq)
            {
                p.last_rejected = Some((h.seq, why.to_string()));
            }
        }
    }

    /// Marks `h.seq` settled; `None` when it already was.
    fn settle(&mut self, h: &Header) -> Option<&mut SourceProgress> {
        let p = self.sources.entry(h.source).or_default();
        if h.seq < p.next_expected() || !p.ahead.insert(h.seq) {
            return None;
        }
        while p.ahead.remove(&p.next_expected()) {
            p.durable = Some(p.next_expected());
        }
        Some(p)
    }

    /// Transitions rejected of `source`.
    pub fn rejected(&self, source: u32) -> u64 {
        self.sources.get(&source).map_or(0, |p| p.rejected)
    }

    /// Transitions stored of `source`.
    pub fn stored(&self, source: u32) -> u64 {
        self.sources.get(&source).map_or(0, |p| p.stored)
    }

    /// Highest seq of `source` up to which everything is settled (stored or rejected).
    pub fn durable(&self, source: u32) -> Option<u64> {
        self.sources.get(&source).and_then(|p| p.durable)
    }

    /// The ack reporting every source (the first [`MAX_ACK_SOURCES`] by source id).
    pub fn ack(&self) -> Ack {
        let mut ack = Ack::default();
        for (slot, (source, p)) in ack.sources.iter_mut().zip(self.sources.iter()) {
            if let Some(d) = p.durable {
                *slot = SourceAck {
                    source: *source,
                    used: 1,
                    durable_seq: d,
                    stored: p.stored,
                    stored_per_stage: p.stored_per_stage,
                    last_episode: p.last_stored.map_or(0, |l| l.0),
                    last_stage: p.last_stored.map_or(0, |l| l.1),
                    rejected: p.rejected,
                    ..SourceAck::default()
                };
                if let Some((seq, why)) = &p.last_rejected {
                    slot.last_rejected_seq = *seq;
                    slot.set_rejected_reason(why);
                }
            }
        }
        ack
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(source: u32, seq: u64) -> Header {
        Header::new(source, seq, 0, 0, 0.0)
    }

    #[test]
    fn in_order_arrivals_advance_durable() {
        let mut t = AckTracker::new();
        for seq in 0..5 {
            assert_eq!(t.accept(&h(1, seq)), Arrival::New);
            t.mark_stored(&h(1, seq));
        }
        assert_eq!(t.durable(1), Some(4));
        assert_eq!(t.accept(&h(1, 3)), Arrival::Duplicate);
        assert_eq!(t.ack().for_source(1).map(|s| s.durable_seq), Some(4));
    }

    #[test]
    fn a_gap_holds_the_ack_back_until_it_is_filled() {
        let mut t = AckTracker::new();
        t.mark_stored(&h(1, 0));
        assert_eq!(t.accept(&h(1, 2)), Arrival::Gap { expected: 1 });
        t.mark_stored(&h(1, 2));
        t.mark_stored(&h(1, 3));
        assert_eq!(t.durable(1), Some(0), "seq 1 is missing");
        assert_eq!(t.accept(&h(1, 2)), Arrival::Duplicate);
        assert_eq!(t.accept(&h(1, 1)), Arrival::New);
        t.mark_stored(&h(1, 1));
        assert_eq!(t.durable(1), Some(3));
        assert_eq!(t.stored(1), 4);
    }

    #[test]
    fn sources_are_independent_and_rebuild_from_the_log() {
        let log = [h(1, 0), h(2, 0), h(1, 1), h(1, 1), h(2, 1)];
        let t = AckTracker::from_stored(log.iter());
        assert_eq!(t.durable(1), Some(1));
        assert_eq!(t.durable(2), Some(1));
        assert_eq!(t.stored(1), 2);
        let ack = t.ack();
        assert_eq!(ack.for_source(2).map(|s| s.stored), Some(2));
        assert!(ack.for_source(3).is_none());
    }

    #[test]
    fn the_ack_reports_stored_counts_per_stage_and_the_latest_stage() {
        let mut t = AckTracker::new();
        // Episode 0 complete (stages 0..3), episode 1 up to stage 1; seq 6 arrives late.
        let at = |seq: u64, episode: u64, stage: u32| Header::new(1, seq, episode, stage, 0.0);
        for h in [
            at(0, 0, 0),
            at(1, 0, 1),
            at(2, 0, 2),
            at(3, 0, 3),
            at(4, 1, 0),
            at(6, 1, 2),
        ] {
            t.mark_stored(&h);
        }
        t.mark_stored(&at(5, 1, 1));
        let ack = t.ack();
        let s = ack.for_source(1).expect("source 1");
        assert_eq!(s.stored, 7);
        assert_eq!(&s.stored_per_stage[..4], &[2, 2, 2, 1]);
        assert_eq!((s.last_episode, s.last_stage), (1, 2));
    }

    #[test]
    fn a_rejection_settles_its_seq_and_the_ack_says_why() {
        let mut t = AckTracker::new();
        t.mark_stored(&h(1, 0));
        t.mark_stored(&h(1, 2));
        assert_eq!(t.durable(1), Some(0));
        let why = "stage 2 state has 5 values, the chain needs 6 — ".repeat(3);
        t.mark_rejected(&h(1, 1), &why);
        assert_eq!(
            t.durable(1),
            Some(2),
            "the rejected seq no longer holds the ack back"
        );
        assert_eq!((t.stored(1), t.rejected(1)), (2, 1));
        assert_eq!(
            t.accept(&h(1, 1)),
            Arrival::Duplicate,
            "a re-send of it is ignored"
        );
        // Settled once: marking it again changes nothing.
        t.mark_rejected(&h(1, 1), "again");
        t.mark_stored(&h(1, 1));
        assert_eq!((t.stored(1), t.rejected(1)), (2, 1));
        let ack = t.ack();
        let s = ack.for_source(1).expect("source 1");
        assert_eq!((s.durable_seq, s.stored, s.rejected), (2, 2, 1));
        assert_eq!(s.last_rejected_seq, 1);
        // Cut to the field at a character boundary (the dash is 3 bytes).
        assert!(why.starts_with(s.rejected_reason()));
        assert!(s.rejected_reason().len() <= tasklevel_msgs::REJECT_REASON_LEN);
        assert!(s.rejected_reason().len() > 80, "{}", s.rejected_reason());
        tasklevel_msgs::Message::validate(&ack).expect("a valid ack");
    }
}
