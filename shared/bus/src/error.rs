//! The bus error type.

use std::time::Duration;
use tasklevel_msgs::ValidationError;

/// Everything that can go wrong on the bus. A misbehaving or dead peer shows up here as
/// a value, never as a panic.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The run prefix is not usable as an iceoryx2 file-name prefix.
    #[error("invalid bus prefix {prefix:?}: {why}")]
    Prefix {
        /// The prefix as given.
        prefix: String,
        /// What is wrong with it (empty, too long, a character not allowed).
        why: String,
    },
    /// No prefix was given and the environment variable is not set.
    #[error("no bus prefix: set {0} or pass one")]
    NoPrefix(&'static str),
    /// An iceoryx2 call failed.
    #[error("iceoryx2 {op} failed on {service}: {detail}")]
    Ipc {
        /// The operation that failed, e.g. `"node list"`.
        op: &'static str,
        /// The service it was on (the run prefix for node-level operations).
        service: String,
        /// iceoryx2's error, debug-formatted.
        detail: String,
    },
    /// Nothing arrived before the deadline.
    #[error("timed out after {0:?} waiting for {1}")]
    Timeout(Duration, String),
    /// SIGTERM or SIGINT arrived while waiting.
    #[error("termination requested")]
    Terminated,
    /// A peer sent a payload that failed validation.
    #[error("rejected {message} from a peer: {source}")]
    Rejected {
        /// The payload type's [`Message::NAME`](tasklevel_msgs::Message::NAME).
        message: &'static str,
        /// The check it failed.
        #[source]
        source: ValidationError,
    },
    /// A request found no server to answer it.
    #[error("no {0} server is connected")]
    NoServer(String),
    /// A local value does not fit the contract (caller error).
    #[error("cannot send {message}: {why}")]
    Unsendable {
        /// The payload type's [`Message::NAME`](tasklevel_msgs::Message::NAME).
        message: &'static str,
        /// The check it failed or the capacity it exceeds.
        why: String,
    },
}

impl BusError {
    pub(crate) fn ipc(op: &'static str, service: &str, detail: impl std::fmt::Debug) -> Self {
        BusError::Ipc {
            op,
            service: service.to_string(),
            detail: format!("{detail:?}"),
        }
    }

    /// True for a deadline that passed (the caller may simply retry).
    pub fn is_timeout(&self) -> bool {
        matches!(self, BusError::Timeout(..))
    }
}
