//! Who else is on the bus: dead-peer detection and cleanup, and removing a run's files.

use crate::{Bus, BusError, Svc};
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// Liveness of a peer node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerState {
    /// Its process runs.
    Alive,
    /// Its process died without cleaning up (e.g. SIGKILL).
    Dead,
    /// It cannot be inspected (permissions, half-created).
    Unknown,
}

/// One node on the bus.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerInfo {
    /// Unique node id (hex).
    pub id: String,
    /// The node's name (the process role).
    pub name: String,
    /// Process id, when readable.
    pub pid: Option<i32>,
    /// Whether its process still runs, as seen when the list was taken.
    pub state: PeerState,
}

/// A change [`PeerWatch::poll`] saw.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PeerEvent {
    /// A node appeared.
    Joined(PeerInfo),
    /// A node's process died; its resources were cleaned up.
    Died(PeerInfo),
    /// A node went away cleanly.
    Left(PeerInfo),
}

impl Bus {
    /// Every node on this run's bus, this one included.
    pub fn peers(&self) -> Result<Vec<PeerInfo>, BusError> {
        let mut out = Vec::new();
        Node::<Svc>::list(self.config(), |state| {
            let (id, details, state) = match &state {
                NodeState::Alive(v) => (v.id().to_string(), v.details().clone(), PeerState::Alive),
                NodeState::Dead(v) => (v.id().to_string(), v.details().clone(), PeerState::Dead),
                NodeState::Inaccessible(id) | NodeState::Undefined(id) => {
                    (id.to_string(), None, PeerState::Unknown)
                }
            };
            out.push(PeerInfo {
                id,
                name: details
                    .as_ref()
                    .map(|d| d.name().as_str().to_string())
                    .unwrap_or_default(),
                pid: details.as_ref().map(|d| d.process_id().value()),
                state,
            });
            CallbackProgression::Continue
        })
        .map_err(|e| BusError::ipc("node list", self.prefix(), e))?;
        Ok(out)
    }

    /// Removes what dead nodes left behind (their port slots, so a restarted peer is not
    /// refused). Returns the number of nodes cleaned.
    pub fn cleanup_dead_peers(&self) -> u64 {
        self.node().try_cleanup_dead_nodes().cleanups
    }

    /// This node's own id (hex), to tell it apart in [`Bus::peers`].
    pub fn node_id(&self) -> String {
        self.node().id().to_string()
    }
}

/// Tracks the peers of a bus between polls.
#[derive(Debug, Default)]
pub struct PeerWatch {
    known: BTreeMap<String, PeerInfo>,
}

impl PeerWatch {
    /// An empty watch; the first poll reports every current peer as joined.
    pub fn new() -> Self {
        Self::default()
    }

    /// Lists the nodes, reports what changed since the last poll, and cleans up dead
    /// nodes (after reporting them). Cheap enough to call every few hundred milliseconds.
    pub fn poll(&mut self, bus: &Bus) -> Result<Vec<PeerEvent>, BusError> {
        let me = bus.node_id();
        let mut events = Vec::new();
        let mut seen = BTreeMap::new();
        let mut any_dead = false;
        for peer in bus.peers()? {
            if peer.id == me {
                continue;
            }
            match peer.state {
                PeerState::Dead => {
                    any_dead = true;
                    events.push(PeerEvent::Died(peer));
                }
                _ => {
                    if !self.known.contains_key(&peer.id) {
                        events.push(PeerEvent::Joined(peer.clone()));
                    }
                    seen.insert(peer.id.clone(), peer);
                }
            }
        }
        for (id, peer) in &self.known {
            let died = events
                .iter()
                .any(|e| matches!(e, PeerEvent::Died(p) if &p.id == id));
            if !seen.contains_key(id) && !died {
                events.push(PeerEvent::Left(peer.clone()));
            }
        }
        self.known = seen;
        if any_dead {
            bus.cleanup_dead_peers();
        }
        Ok(events)
    }

    /// Peers alive at the last poll.
    pub fn alive(&self) -> impl Iterator<Item = &PeerInfo> {
        self.known.values()
    }
}

/// Removes every file of the run `prefix` from `/dev/shm` and the iceoryx2 root
/// directory. Call it only when no process of the run is left. Returns the number of
/// entries removed.
pub fn remove_bus_files(prefix: &str) -> std::io::Result<usize> {
    if prefix.is_empty() {
        return Ok(0);
    }
    let mut removed = 0;
    removed += remove_prefixed(Path::new("/dev/shm"), prefix, false)?;
    removed += remove_prefixed(Path::new("/tmp/iceoryx2"), prefix, true)?;
    Ok(removed)
}

fn remove_prefixed(dir: &Path, prefix: &str, recurse: bool) -> std::io::Result<usize> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e),
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let path = entry.path();
        let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
        let matches = entry.file_name().to_string_lossy().starts_with(prefix);
        if matches {
            let result = if is_dir {
                std::fs::remove_dir_all(&path)
            } else {
                std::fs::remove_file(&path)
            };
            if result.is_ok() {
                removed += 1;
            }
        } else if recurse && is_dir {
            removed += remove_prefixed(&path, prefix, true)?;
        }
    }
    Ok(removed)
}
