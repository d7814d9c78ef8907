//! The IPC contract: every payload that crosses a process boundary, the service names,
//! and the checks a receiver runs on a payload before it trusts it.
//!
//! Payloads are `#[repr(C)]`, fixed-size and heap-free so they can live in iceoryx2 shared
//! memory; dimensions travel as explicit lengths. Nothing here depends on iceoryx2 except
//! the `ZeroCopySend` derive. Flags are `u8` (never `bool`: a peer can write any byte into
//! shared memory and an invalid `bool` is undefined behaviour).

#![warn(missing_docs)]

// The `ZeroCopySend` derive expands to `unsafe impl`; the layouts it vouches for are
// plain `repr(C)` data with no pointers.
#[allow(unsafe_code)]
mod payloads;
mod services;
mod validate;
// Byte views of the payloads; the layouts are checked to have no padding.
#[allow(unsafe_code)]
pub mod wire;

pub use payloads::*;
pub use services::*;
pub use validate::{Message, ValidationError, crc32};

/// Version of this contract. Bump it whenever a payload layout or meaning changes.
pub const PROTOCOL_VERSION: u32 = 3;

/// Capacity of a state vector (the redundant feature set needs 24).
pub const MAX_STATE_DIM: usize = 32;
/// Capacity of one stage's action vector (the pouring task needs 2).
pub const MAX_ACTION_DIM: usize = 8;
/// Capacity of the number of stages in a chain (the pouring task has 4 sub-processes).
pub const MAX_STAGES: usize = 8;
/// Capacity of the reward-parameter vector carried by a plan request.
pub const MAX_REWARD_PARAMS: usize = 8;
/// Capacity of the list of senders an ack reports on.
pub const MAX_ACK_SOURCES: usize = 8;
/// Largest serialized model accepted on a model-update service (bytes).
pub const MAX_MODEL_BYTES: usize = 64 << 20;
