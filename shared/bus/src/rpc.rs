//! Request-response for plans, with an event service on each side so that neither the
//! client nor the server busy-loops: `S/request` wakes the server, `S/response` the
//! client.

use crate::node::{OwnedListener, drain, recv_until, stamp};
use crate::{Bus, BusError, Svc, WaitMode};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::request_response::PortFactory;
use std::time::{Duration, Instant};
use tasklevel_msgs::{MAX_PORTS, Message, PLANS, PlanRequest, PlanResponse};

type RrService<Req, Resp> = PortFactory<Svc, Req, (), Resp, ()>;

fn open_service<Req, Resp>(bus: &Bus, name: &str) -> Result<RrService<Req, Resp>, BusError>
where
    Req: Message + ZeroCopySend,
    Resp: Message + ZeroCopySend,
{
    bus.node()
        .service_builder(&Bus::service_name(name)?)
        .request_response::<Req, Resp>()
        .max_servers(MAX_PORTS)
        .max_clients(MAX_PORTS)
        .max_nodes(MAX_PORTS)
        .max_active_requests_per_client(4)
        .max_response_buffer_size(4)
        .open_or_create()
        .map_err(|e| BusError::ipc("request_response open_or_create", name, e))
}

/// Asks a server and waits for its answer.
pub struct Client<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> {
    name: String,
    service: RrService<Req, Resp>,
    port: iceoryx2::port::client::Client<Svc, Req, (), Resp, ()>,
    request_event: Notifier<Svc>,
    response_event: OwnedListener,
    next_seq: u64,
    source: u32,
    rejected: u64,
}

/// The plan client (simulator, bridge).
pub type PlanClient = Client<PlanRequest, PlanResponse>;

impl<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> std::fmt::Debug
    for Client<Req, Resp>
{
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("service", &self.name)
            .field("next_seq", &self.next_seq)
            .finish()
    }
}

/// How often a waiting [`Client::request_while`] calls its `meanwhile`.
pub const MEANWHILE_EVERY: Duration = Duration::from_millis(50);

impl<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> Client<Req, Resp> {
    fn create(bus: &Bus, name: &str, source: u32) -> Result<Self, BusError> {
        let service = open_service::<Req, Resp>(bus, name)?;
        let port = service
            .client_builder()
            .create()
            .map_err(|e| BusError::ipc("client create", name, e))?;
        let response_event = bus.owned_listener(name, "response")?;
        let request_event = bus.event_notifier(name, "request")?;
        Ok(Self {
            name: name.to_string(),
            service,
            port,
            request_event,
            response_event,
            next_seq: 0,
            source,
            rejected: 0,
        })
    }

    /// Number of servers currently offering the service.
    pub fn server_count(&self) -> usize {
        self.service.dynamic_config().number_of_servers()
    }

    /// Responses that failed validation so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Stamps seq and source on `req`, sends it, and waits up to `timeout` for the
    /// answer whose header echoes that seq. Waits for a server to appear first (a request
    /// sent while none exists would "succeed" with zero connections and never be
    /// answered). Returns `Err(Timeout)` or `Err(NoServer)` when no answer comes.
    pub fn request(
        &mut self,
        bus: &Bus,
        req: Req,
        timeout: Duration,
        mode: WaitMode,
    ) -> Result<Resp, BusError> {
        self.request_while(bus, req, timeout, mode, || Ok(()))
    }

    /// [`request`](Self::request), calling `meanwhile` about every
    /// [`MEANWHILE_EVERY`] while it waits (for a server or for the answer): a sender
    /// that blocks on a plan keeps re-sending what a restarted learner has not acked.
    pub fn request_while(
        &mut self,
        bus: &Bus,
        mut req: Req,
        timeout: Duration,
        mode: WaitMode,
        mut meanwhile: impl FnMut() -> Result<(), BusError>,
    ) -> Result<Resp, BusError> {
        let start = Instant::now();
        let mut last_meanwhile = start;
        let mut meanwhile = move || {
            if last_meanwhile.elapsed() >= MEANWHILE_EVERY {
                last_meanwhile = Instant::now();
                meanwhile()
            } else {
                Ok(())
            }
        };
        let seq = self.next_seq;
        self.next_seq += 1;
        stamp(&mut req, seq, self.source)?;
        // A server may exist yet not be connected to this client's port on the first
        // try, or a connection may lead to a server that just went away (a restarted
        // planner): re-send until a live connection answers or the deadline passes.
        let mut last_err = BusError::NoServer(self.name.clone());
        while start.elapsed() < timeout {
            let left = timeout.saturating_sub(start.elapsed());
            let pending = match bus.wait_until(
                &[],
                left,
                Duration::from_millis(5),
                &format!("a {} server", self.name),
                || {
                    meanwhile()?;
                    if self.server_count() == 0 {
                        return Ok(None);
                    }
                    let pending = self
                        .port
                        .send_copy(req)
                        .map_err(|e| BusError::ipc("request send", &self.name, e))?;
                    Ok((pending.number_of_server_connections() > 0).then_some(pending))
                },
            ) {
                Ok(p) => p,
                Err(BusError::Timeout(..)) => break,
                Err(e) => return Err(e),
            };
            self.request_event
                .notify()
                .map_err(|e| BusError::ipc("notify", &self.name, e))?;
            loop {
                // Read the connection state before draining: a server may answer and drop
                // the request between the two, and its answer must still be taken.
                let connected = pending.is_connected();
                while let Some(resp) = pending
                    .receive()
                    .map_err(|e| BusError::ipc("response receive", &self.name, e))?
                {
                    let msg = *resp.payload();
                    drop(resp);
                    match msg.validate() {
                        Ok(()) if msg.header().seq == seq => return Ok(msg),
                        Ok(()) => {
                            tracing::debug!(service = %self.name, got = msg.header().seq, want = seq, "stale response")
                        }
                        Err(e) => {
                            self.rejected += 1;
                            tracing::warn!(service = %self.name, error = %e, "rejected response");
                        }
                    }
                }
                if !connected {
                    last_err = BusError::NoServer(format!(
                        "{} (the server dropped the request)",
                        self.name
                    ));
                    bus.sleep(Duration::from_millis(2))?;
                    break;
                }
                let left = timeout.saturating_sub(start.elapsed());
                if left.is_zero() {
                    return Err(BusError::Timeout(
                        timeout,
                        format!("{} response", self.name),
                    ));
                }
                meanwhile()?;
                match mode {
                    WaitMode::BusyPoll => std::hint::spin_loop(),
                    WaitMode::Blocking => {
                        bus.wait_owned(&self.response_event, left.min(MEANWHILE_EVERY))?;
                        drain(self.response_event.listener());
                    }
                }
            }
        }
        Err(last_err)
    }
}

/// Serves requests.
pub struct Server<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> {
    name: String,
    port: iceoryx2::port::server::Server<Svc, Req, (), Resp, ()>,
    request_event: OwnedListener,
    response_event: Notifier<Svc>,
    rejected: u64,
}

/// The plan server (planner).
pub type PlanServer = Server<PlanRequest, PlanResponse>;

impl<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> std::fmt::Debug
    for Server<Req, Resp>
{
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server")
            .field("service", &self.name)
            .field("rejected", &self.rejected)
            .finish()
    }
}

/// A received, valid request waiting for its answer.
pub struct PendingPlan<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> {
    active: ActiveRequest<Svc, Req, (), Resp, ()>,
    request: Req,
}

impl<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> std::fmt::Debug
    for PendingPlan<Req, Resp>
{
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PendingPlan")
            .field("request", &self.request)
            .finish()
    }
}

impl<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> PendingPlan<Req, Resp> {
    /// The validated request.
    pub fn request(&self) -> &Req {
        &self.request
    }

    /// Whether the client still waits for this answer.
    pub fn client_waiting(&self) -> bool {
        self.active.is_connected()
    }

    /// Sends the answer; its header's seq is set to the request's so the client can match
    /// it.
    pub fn respond(self, server: &Server<Req, Resp>, mut resp: Resp) -> Result<(), BusError> {
        let h = self.request.header();
        stamp(&mut resp, h.seq, h.source)?;
        self.active
            .send_copy(resp)
            .map_err(|e| BusError::ipc("response send", &server.name, e))?;
        server
            .response_event
            .notify()
            .map_err(|e| BusError::ipc("notify", &server.name, e))?;
        Ok(())
    }
}

impl<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend> Server<Req, Resp> {
    fn create(bus: &Bus, name: &str) -> Result<Self, BusError> {
        let service = open_service::<Req, Resp>(bus, name)?;
        let port = service
            .server_builder()
            .create()
            .map_err(|e| BusError::ipc("server create", name, e))?;
        let request_event = bus.owned_listener(name, "request")?;
        let response_event = bus.event_notifier(name, "response")?;
        Ok(Self {
            name: name.to_string(),
            port,
            request_event,
            response_event,
            rejected: 0,
        })
    }

    /// Requests that failed validation so far (they are dropped unanswered; the client
    /// sees its request disconnected).
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Takes the next valid request, if one waits.
    pub fn try_recv(&mut self) -> Result<Option<PendingPlan<Req, Resp>>, BusError> {
        loop {
            let Some(active) = self
                .port
                .receive()
                .map_err(|e| BusError::ipc("request receive", &self.name, e))?
            else {
                return Ok(None);
            };
            let request = *active.payload();
            match request.validate() {
                Ok(()) => return Ok(Some(PendingPlan { active, request })),
                Err(e) => {
                    self.rejected += 1;
                    tracing::warn!(service = %self.name, error = %e, "rejected request");
                }
            }
        }
    }

    /// Waits up to `timeout` for the next valid request.
    pub fn recv_timeout(
        &mut self,
        bus: &Bus,
        timeout: Duration,
        mode: WaitMode,
    ) -> Result<Option<PendingPlan<Req, Resp>>, BusError> {
        recv_until(bus, self, timeout, mode, Self::try_recv, |s| {
            &s.request_event
        })
    }

    /// The request listener, to wait on together with other events.
    pub fn listener(&self) -> &Listener<Svc> {
        self.request_event.listener()
    }

    /// Drains the request listener (after a multi-listener wait woke on it).
    pub fn clear_events(&self) {
        drain(self.request_event.listener());
    }
}

impl Bus {
    /// A client of the plan service.
    pub fn plan_client(&self, source: u32) -> Result<PlanClient, BusError> {
        Client::create(self, PLANS, source)
    }

    /// The server of the plan service.
    pub fn plan_server(&self) -> Result<PlanServer, BusError> {
        Server::create(self, PLANS)
    }

    /// A client of any request-response service of the contract.
    pub fn client<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend>(
        &self,
        service: &str,
        source: u32,
    ) -> Result<Client<Req, Resp>, BusError> {
        Client::create(self, service, source)
    }

    /// A server of any request-response service of the contract.
    pub fn server<Req: Message + ZeroCopySend, Resp: Message + ZeroCopySend>(
        &self,
        service: &str,
    ) -> Result<Server<Req, Resp>, BusError> {
        Server::create(self, service)
    }
}
