//! Variable-size payloads: a `[u8]` slice service with a [`ModelUpdate`] user header,
//! power-of-two allocation (a bigger model makes the publisher grow its segment), and
//! history 1 so that a restarted subscriber gets the latest model at once.

use crate::node::{OwnedListener, drain, recv_until, serve_joiners, stamp};
use crate::{Bus, BusError, Svc, WaitMode};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use std::time::Duration;
use tasklevel_msgs::{MAX_MODEL_BYTES, MAX_PORTS, Message, ModelUpdate, crc32};

/// First segment size; grows by powers of two.
const INITIAL_SLICE_LEN: usize = 64 << 10;

fn open_service(
    bus: &Bus,
    name: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ModelUpdate>,
    BusError,
> {
    bus.node()
        .service_builder(&Bus::service_name(name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<ModelUpdate>()
        .max_publishers(MAX_PORTS)
        .max_subscribers(MAX_PORTS)
        .max_nodes(MAX_PORTS)
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .open_or_create()
        .map_err(|e| BusError::ipc("blob open_or_create", name, e))
}

/// Publishes serialized models (or any bytes) with a [`ModelUpdate`] header.
pub struct BlobPublisher {
    name: String,
    port: iceoryx2::port::publisher::Publisher<Svc, [u8], ModelUpdate>,
    data: Notifier<Svc>,
    ready: Listener<Svc>,
    next_seq: u64,
    source: u32,
}

impl std::fmt::Debug for BlobPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BlobPublisher")
            .field("service", &self.name)
            .finish()
    }
}

impl BlobPublisher {
    /// Hands the latest blob to subscribers that announced themselves since the last call
    /// (a restarted planner gets the current model at once). Call it from the owner's
    /// wait loop. Returns whether any joined.
    pub fn serve_joiners(&self) -> Result<bool, BusError> {
        serve_joiners(&self.name, &self.ready, &self.port, &self.data)
    }

    /// The ready listener, to wait on together with other events.
    pub fn ready_listener(&self) -> &Listener<Svc> {
        &self.ready
    }

    /// Sends `payload` with `header`; fills in seq, source, length and checksum.
    pub fn send(&mut self, mut header: ModelUpdate, payload: &[u8]) -> Result<u64, BusError> {
        if payload.len() > MAX_MODEL_BYTES {
            return Err(BusError::Unsendable {
                message: ModelUpdate::NAME,
                why: format!("{} bytes exceed {MAX_MODEL_BYTES}", payload.len()),
            });
        }
        let seq = self.next_seq;
        header.payload_len = payload.len() as u64;
        header.checksum = crc32(payload);
        stamp(&mut header, seq, self.source)?;
        self.send_raw(header, payload)?;
        self.next_seq += 1;
        Ok(seq)
    }

    /// Sends header and bytes as given (tests put corrupt updates on the wire with it).
    pub fn send_raw(&self, header: ModelUpdate, payload: &[u8]) -> Result<(), BusError> {
        let mut sample = self
            .port
            .loan_slice_uninit(payload.len())
            .map_err(|e| BusError::ipc("loan slice", &self.name, e))?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(payload);
        sample
            .send()
            .map_err(|e| BusError::ipc("send", &self.name, e))?;
        self.data
            .notify()
            .map_err(|e| BusError::ipc("notify", &self.name, e))?;
        Ok(())
    }
}

/// Receives blobs; checks header, length and checksum before handing the bytes out.
pub struct BlobSubscriber {
    name: String,
    port: iceoryx2::port::subscriber::Subscriber<Svc, [u8], ModelUpdate>,
    data: OwnedListener,
    _announce: Notifier<Svc>,
    rejected: u64,
}

impl std::fmt::Debug for BlobSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BlobSubscriber")
            .field("service", &self.name)
            .field("rejected", &self.rejected)
            .finish()
    }
}

impl BlobSubscriber {
    /// Hands the next valid blob to `f` straight from shared memory (no copy); returns
    /// what `f` returned, or `None` when nothing valid waits.
    pub fn try_recv_with<R>(
        &mut self,
        mut f: impl FnMut(&ModelUpdate, &[u8]) -> R,
    ) -> Result<Option<R>, BusError> {
        loop {
            let Some(sample) = self
                .port
                .receive()
                .map_err(|e| BusError::ipc("receive", &self.name, e))?
            else {
                return Ok(None);
            };
            let header = *sample.user_header();
            match header.validate_payload(sample.payload()) {
                Ok(()) => return Ok(Some(f(&header, sample.payload()))),
                Err(e) => {
                    self.rejected += 1;
                    tracing::warn!(service = %self.name, error = %e, "rejected blob");
                }
            }
        }
    }

    /// The next valid blob, copied out.
    pub fn try_recv(&mut self) -> Result<Option<(ModelUpdate, Vec<u8>)>, BusError> {
        self.try_recv_with(|h, b| (*h, b.to_vec()))
    }

    /// Waits up to `timeout` for the next valid blob and hands it to `f`.
    pub fn recv_with_timeout<R>(
        &mut self,
        bus: &Bus,
        timeout: Duration,
        mut f: impl FnMut(&ModelUpdate, &[u8]) -> R,
    ) -> Result<Option<R>, BusError> {
        recv_until(
            bus,
            self,
            timeout,
            WaitMode::Blocking,
            |s| s.try_recv_with(&mut f),
            |s| &s.data,
        )
    }

    /// Blobs that failed their checks so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// The data listener, to wait on together with other events.
    pub fn listener(&self) -> &Listener<Svc> {
        self.data.listener()
    }

    /// Drains the data listener.
    pub fn clear_events(&self) {
        drain(self.data.listener());
    }
}

impl Bus {
    /// A publisher of blobs on `service` (e.g. [`tasklevel_msgs::model_service`]).
    pub fn blob_publisher(&self, service: &str, source: u32) -> Result<BlobPublisher, BusError> {
        let factory = open_service(self, service)?;
        let port = factory
            .publisher_builder()
            .initial_max_slice_len(INITIAL_SLICE_LEN)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| BusError::ipc("blob publisher create", service, e))?;
        let data = self.event_notifier(service, "data")?;
        let ready = self.event_listener(service, "ready")?;
        Ok(BlobPublisher {
            name: service.to_string(),
            port,
            data,
            ready,
            next_seq: 0,
            source,
        })
    }

    /// A subscriber of blobs on `service`; receives the latest one at once if any.
    pub fn blob_subscriber(&self, service: &str) -> Result<BlobSubscriber, BusError> {
        let factory = open_service(self, service)?;
        let port = factory
            .subscriber_builder()
            .create()
            .map_err(|e| BusError::ipc("blob subscriber create", service, e))?;
        let data = self.owned_listener(service, "data")?;
        let announce = self.announce(service)?;
        Ok(BlobSubscriber {
            name: service.to_string(),
            port,
            data,
            _announce: announce,
            rejected: 0,
        })
    }
}
