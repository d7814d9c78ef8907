//! Typed helpers over iceoryx2 so that no process touches raw iceoryx2 calls.
//!
//! - [`Bus`]: a node under a run prefix, the factory of every port, and the waits.
//! - [`Publisher`] / [`Subscriber`]: a typed publish-subscribe service paired with an
//!   event service (data arrival) and a ready service (the start-up handshake).
//! - [`PlanClient`] / [`PlanServer`]: request-response with events on both sides.
//! - [`BlobPublisher`] / [`BlobSubscriber`]: `[u8]` slices with a typed header (models).
//! - [`ReliableSender`] / [`AckTracker`]: transitions that are never lost.
//! - [`PeerWatch`]: dead-peer detection and cleanup; [`remove_bus_files`]: teardown.
//!
//! iceoryx2 ports are not `Send`: keep every port on the thread that created it.

#![warn(missing_docs)]

mod blob;
mod error;
mod node;
mod peers;
mod pubsub;
mod reliable;
mod rpc;

pub use blob::{BlobPublisher, BlobSubscriber};
pub use error::BusError;
/// The bound every payload type of a port has (the contract's payloads derive it).
pub use iceoryx2::prelude::ZeroCopySend;
pub use node::{Bus, PREFIX_ENV, WaitMode, Wake, prefix_from_env, unique_prefix};
pub use peers::{PeerEvent, PeerInfo, PeerState, PeerWatch, remove_bus_files};
pub use pubsub::{Publisher, Subscriber, SubscriberStats};
pub use reliable::{AckTracker, Arrival, ReliableSender};
pub use rpc::{PendingPlan, PlanClient, PlanServer};

/// The iceoryx2 service flavour used by every process.
pub(crate) type Svc = iceoryx2::service::ipc::Service;

/// An event listener of this bus, for multi-source waits with [`Bus::wait_any`].
pub type EventListener = iceoryx2::port::listener::Listener<Svc>;
