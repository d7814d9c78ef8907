//! The [`Bus`]: one iceoryx2 node under a run prefix, and the waits every port uses.

use crate::{BusError, Svc};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use std::time::{Duration, Instant};

/// Environment variable that carries the run's bus prefix to every process.
pub const PREFIX_ENV: &str = "TASKLEVEL_BUS_PREFIX";

/// How a receiver waits for data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WaitMode {
    /// Sleep in a WaitSet until an event or the deadline (the default: no busy loops).
    #[default]
    Blocking,
    /// Spin on the port (lowest latency, burns a core; opt-in).
    BusyPoll,
}

/// Why a wait returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// At least one of the listeners was notified.
    Event,
    /// The timeout passed first.
    Timeout,
}

/// The prefix from [`PREFIX_ENV`].
pub fn prefix_from_env() -> Result<String, BusError> {
    std::env::var(PREFIX_ENV).map_err(|_| BusError::NoPrefix(PREFIX_ENV))
}

/// A prefix no other run on this machine uses: `tl_<pid>_<nanos>_`.
pub fn unique_prefix(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let tag: String = tag
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .take(16)
        .collect();
    format!(
        "tl{tag}_{}_{:x}_",
        std::process::id(),
        nanos & 0xffff_ffff_ffff
    )
}

fn check_prefix(prefix: &str) -> Result<(), BusError> {
    let bad = |why: &str| BusError::Prefix {
        prefix: prefix.to_string(),
        why: why.to_string(),
    };
    if prefix.is_empty() {
        return Err(bad("empty"));
    }
    if prefix.len() > 64 {
        return Err(bad("longer than 64 bytes"));
    }
    if !prefix
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
    {
        return Err(bad(
            "only ASCII letters, digits, '_', '-' and '.' are allowed",
        ));
    }
    Ok(())
}

/// The iceoryx2 configuration of a run: every file it creates starts with `prefix`.
pub(crate) fn config_for(prefix: &str) -> Result<Config, BusError> {
    check_prefix(prefix)?;
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| BusError::Prefix {
        prefix: prefix.to_string(),
        why: format!("{e:?}"),
    })?;
    Ok(config)
}

/// One process's (or thread's) view of a run's bus.
pub struct Bus {
    node: Node<Svc>,
    config: Config,
    prefix: String,
    name: String,
    waitset: WaitSet<Svc>,
}

impl std::fmt::Debug for Bus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus")
            .field("prefix", &self.prefix)
            .field("name", &self.name)
            .finish()
    }
}

/// iceoryx2 0.10 creates the bus's global management segment (a node counter) readable
/// and writable by every user; every other bus file is the user's only. Bring it in line
/// (its creator owns it; the user's other processes keep their access).
fn restrict_global_segment(prefix: &str) {
    use std::os::unix::fs::PermissionsExt;
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if name.starts_with(prefix) && name.ends_with(".global_mgmt") {
            let path = e.path();
            if let Ok(md) = std::fs::metadata(&path)
                && md.permissions().mode() & 0o077 != 0
                && let Err(err) =
                    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))
            {
                tracing::debug!(file = %path.display(), %err, "cannot restrict the bus's global segment");
            }
        }
    }
}

impl Bus {
    /// Opens a node called `name` (the process's role, e.g. "learner") on the bus of
    /// `prefix`. Cleans up what dead peers left behind first, so that a restarted process
    /// is not refused a port a killed one still holds.
    pub fn open(prefix: &str, name: &str) -> Result<Self, BusError> {
        iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error);
        let config = config_for(prefix)?;
        let node_name = NodeName::new(name).map_err(|e| BusError::ipc("node name", name, e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Svc>()
            .map_err(|e| BusError::ipc("node create", name, e))?;
        node.try_cleanup_dead_nodes();
        // iceoryx2 installs its SIGTERM/SIGINT capture at the first termination check,
        // not at node creation: check once now, or a SIGTERM before the first wait (a
        // learner busy training) takes the default action and kills the process.
        if node.wait(Duration::ZERO).is_err() {
            return Err(BusError::Terminated);
        }
        restrict_global_segment(prefix);
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Svc>()
            .map_err(|e| BusError::ipc("waitset create", name, e))?;
        Ok(Self {
            node,
            config,
            prefix: prefix.to_string(),
            name: name.to_string(),
            waitset,
        })
    }

    /// Opens a node on the bus named by [`PREFIX_ENV`].
    pub fn from_env(name: &str) -> Result<Self, BusError> {
        Self::open(&prefix_from_env()?, name)
    }

    /// The run prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// This node's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub(crate) fn node(&self) -> &Node<Svc> {
        &self.node
    }

    pub(crate) fn config(&self) -> &Config {
        &self.config
    }

    pub(crate) fn service_name(name: &str) -> Result<ServiceName, BusError> {
        ServiceName::new(name).map_err(|e| BusError::ipc("service name", name, e))
    }

    pub(crate) fn event_service(
        &self,
        name: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Svc>, BusError> {
        self.node
            .service_builder(&Self::service_name(name)?)
            .event()
            .max_nodes(tasklevel_msgs::MAX_PORTS)
            .max_listeners(tasklevel_msgs::MAX_PORTS)
            .max_notifiers(tasklevel_msgs::MAX_PORTS)
            .open_or_create()
            .map_err(|e| BusError::ipc("event open_or_create", name, e))
    }

    /// A notifier on the event service `{name}/{event}` (errors name the port's `name`).
    pub(crate) fn event_notifier(
        &self,
        name: &str,
        event: &str,
    ) -> Result<Notifier<Svc>, BusError> {
        self.event_service(&format!("{name}/{event}"))?
            .notifier_builder()
            .create()
            .map_err(|e| BusError::ipc("notifier create", name, e))
    }

    /// A listener on the event service `{name}/{event}` (errors name the port's `name`).
    pub(crate) fn event_listener(
        &self,
        name: &str,
        event: &str,
    ) -> Result<Listener<Svc>, BusError> {
        self.event_service(&format!("{name}/{event}"))?
            .listener_builder()
            .create()
            .map_err(|e| BusError::ipc("listener create", name, e))
    }

    /// A listener on `{name}/{event}` with a WaitSet of its own (see [`OwnedListener`]).
    pub(crate) fn owned_listener(
        &self,
        name: &str,
        event: &str,
    ) -> Result<OwnedListener, BusError> {
        let listener = self.event_listener(name, event)?;
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Svc>()
            .map_err(|e| BusError::ipc("waitset create", name, e))?;
        let guard = waitset
            .attach_notification(&listener)
            .map_err(|e| BusError::ipc("waitset attach", name, e))?;
        // The attachment lives as long as the WaitSet: the guard only detaches on drop,
        // and the WaitSet keeps nothing of it but the file descriptor.
        std::mem::forget(guard);
        Ok(OwnedListener { waitset, listener })
    }

    /// A receiver's half of the ready handshake: once its port and listener exist, it
    /// notifies `{name}/ready` (keep the notifier as long as the port).
    pub(crate) fn announce(&self, name: &str) -> Result<Notifier<Svc>, BusError> {
        let announce = self.event_notifier(name, "ready")?;
        announce
            .notify()
            .map_err(|e| BusError::ipc("notify", name, e))?;
        Ok(announce)
    }

    /// Sleeps in a WaitSet until one of `listeners` is notified or `timeout` passes.
    /// Returns `Err(Terminated)` on SIGTERM/SIGINT. Does not drain the listeners: callers
    /// drain theirs after every wake-up (notifications coalesce).
    pub(crate) fn wait_on(
        &self,
        listeners: &[&Listener<Svc>],
        timeout: Duration,
    ) -> Result<Wake, BusError> {
        let mut guards = Vec::with_capacity(listeners.len());
        for l in listeners {
            guards.push(
                self.waitset
                    .attach_notification(*l)
                    .map_err(|e| BusError::ipc("waitset attach", &self.name, e))?,
            );
        }
        if guards.is_empty() {
            self.sleep(timeout)?;
            return Ok(Wake::Timeout);
        }
        let wake = self.wait_in(&self.waitset, timeout);
        drop(guards);
        wake
    }

    /// One wait in `waitset` for its attached listeners: `Err(Terminated)` on
    /// SIGTERM/SIGINT, the listeners not drained.
    fn wait_in(&self, waitset: &WaitSet<Svc>, timeout: Duration) -> Result<Wake, BusError> {
        let mut woke = false;
        let result = waitset
            .wait_and_process_once_with_timeout(
                |_| {
                    woke = true;
                    CallbackProgression::Continue
                },
                timeout,
            )
            .map_err(|e| BusError::ipc("waitset wait", &self.name, e))?;
        match result {
            WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt => {
                Err(BusError::Terminated)
            }
            _ if woke => Ok(Wake::Event),
            _ => Ok(Wake::Timeout),
        }
    }

    /// [`wait_on`](Self::wait_on) for one listener, in the listener's own WaitSet (no
    /// attach and detach per wait). Same results: `Err(Terminated)` on SIGTERM/SIGINT,
    /// the listener is not drained.
    pub(crate) fn wait_owned(
        &self,
        listener: &OwnedListener,
        timeout: Duration,
    ) -> Result<Wake, BusError> {
        self.wait_in(&listener.waitset, timeout)
    }

    /// Sleeps for `d`, returning `Err(Terminated)` on SIGTERM/SIGINT.
    pub fn sleep(&self, d: Duration) -> Result<(), BusError> {
        self.node.wait(d).map_err(|_| BusError::Terminated)
    }

    /// Waits until `ready()` returns `Some`, checking after every wake of `listeners` and at
    /// least every `poll` (for conditions no event announces), up to `timeout`.
    pub(crate) fn wait_until<T>(
        &self,
        listeners: &[&Listener<Svc>],
        timeout: Duration,
        poll: Duration,
        what: &str,
        mut ready: impl FnMut() -> Result<Option<T>, BusError>,
    ) -> Result<T, BusError> {
        let start = Instant::now();
        loop {
            if let Some(v) = ready()? {
                return Ok(v);
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(BusError::Timeout(timeout, what.to_string()));
            }
            self.wait_on(listeners, left.min(poll))?;
            for l in listeners {
                drain(l);
            }
        }
    }
}

/// An event listener with a WaitSet of its own that it is attached to once, when the port
/// is made. Waiting on a single listener through the shared WaitSet attaches and detaches
/// it on every wait: two `epoll_ctl` calls and, as iceoryx2 0.10 checks the capacity on
/// every attach, an open, read and close of `/proc/sys/fs/epoll/max_user_watches`, as
/// much time as the wake-up itself. Multi-listener waits ([`Bus::wait_any`]) still use
/// the shared WaitSet (a file descriptor can be in several).
pub(crate) struct OwnedListener {
    // Declared before the listener: dropped (its epoll closed) first.
    waitset: WaitSet<Svc>,
    listener: Listener<Svc>,
}

impl std::fmt::Debug for OwnedListener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OwnedListener").finish_non_exhaustive()
    }
}

impl OwnedListener {
    /// The listener, to wait on together with others or to drain.
    pub(crate) fn listener(&self) -> &Listener<Svc> {
        &self.listener
    }
}

/// The receive loop every port shares: `try_once` until it yields, sleeping on the
/// port's listener (or spinning, in busy-poll mode) in between, up to `timeout`.
pub(crate) fn recv_until<P, T>(
    bus: &Bus,
    port: &mut P,
    timeout: Duration,
    mode: WaitMode,
    mut try_once: impl FnMut(&mut P) -> Result<Option<T>, BusError>,
    listener: impl Fn(&P) -> &OwnedListener,
) -> Result<Option<T>, BusError> {
    let start = Instant::now();
    loop {
        if let Some(v) = try_once(port)? {
            return Ok(Some(v));
        }
        let left = timeout.saturating_sub(start.elapsed());
        if left.is_zero() {
            return Ok(None);
        }
        match mode {
            WaitMode::BusyPoll => std::hint::spin_loop(),
            WaitMode::Blocking => {
                bus.wait_owned(listener(port), left)?;
                drain(listener(port).listener());
            }
        }
    }
}

/// Stamps `seq` and `source` on `msg` and checks it against the contract, as every send
/// does before the message goes out.
pub(crate) fn stamp<M: tasklevel_msgs::Message>(
    msg: &mut M,
    seq: u64,
    source: u32,
) -> Result<(), BusError> {
    let h = msg.header_mut();
    h.seq = seq;
    h.source = source;
    msg.validate().map_err(|e| BusError::Unsendable {
        message: M::NAME,
        why: e.to_string(),
    })
}

/// True when a receiver announced itself on `ready` since the last call (consumes the
/// announcements).
pub(crate) fn take_joiners(ready: &Listener<Svc>) -> bool {
    let mut any = false;
    let _ = ready.try_wait(|_| any = true);
    any
}

/// A publisher's half of the ready handshake: when a receiver announced itself on
/// `ready`, connects `port` to it (which hands it the history) and wakes it on `data`,
/// as the history went out without a send. Returns whether any joined.
pub(crate) fn serve_joiners(
    name: &str,
    ready: &Listener<Svc>,
    port: &impl UpdateConnections,
    data: &Notifier<Svc>,
) -> Result<bool, BusError> {
    if !take_joiners(ready) {
        return Ok(false);
    }
    port.update_connections()
        .map_err(|e| BusError::ipc("update connections", name, e))?;
    data.notify()
        .map_err(|e| BusError::ipc("notify", name, e))?;
    Ok(true)
}

/// Consumes every pending notification of `listener` (they coalesce; a stale one would
/// make the next wait return at once).
pub(crate) fn drain(listener: &Listener<Svc>) {
    // An error here means the listener is broken; the next wait reports it.
    let _ = listener.try_wait(|_| {});
}
