//! # dejavu-client
//!
//! The library a SLAM backend links to talk to a running dejavu pipeline over iceoryx2:
//! connect to the pipeline's [`Endpoint`] ([`Client::connect`]; [`Endpoint::load`] reads it
//! from the pipeline's config file), receive loop closures and map
//! acknowledgements as they are published ([`Client::wait`], [`Client::closures`],
//! [`Client::acks`]), and query the map: best k matches of a stored frame
//! ([`Client::query_seq`]), of a descriptor ("where am I?", [`Client::query_descriptor`]), and
//! statistics with per-stage latency summaries ([`Client::stats`]). Waits sleep on the mapper's
//! `map/updates` event; nothing polls.
//!
//! A connection takes only the ports it uses: the closure and ack subscribers when it asks for
//! them ([`Client::connect`] does, [`Client::connect_queries`] does not), the query port at its
//! first query. Each client-facing service admits `transport.max_clients` connections at once.
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let endpoint = dejavu_client::Endpoint::load(std::path::Path::new("configs/default.toml"))?;
//! let client = dejavu_client::Client::connect(&endpoint, "my-slam-backend")?;
//! while client.wait(std::time::Duration::from_secs(1))? {
//!     for c in client.closures()? {
//!         println!(
//!             "frame {} revisits frame {} (confidence {:.3}, distance {})",
//!             c.query_seq, c.match_seq, c.confidence, c.distance
//!         );
//!     }
//! }
//! # Ok(()) }
//! ```

#![warn(missing_docs)]

use std::cell::OnceCell;
use std::time::Duration;

use dejavu_protocol::ports::{
    AckSubscriber, ClosureSubscriber, IpcListener, IpcNotifier, QueryClient,
};
pub use dejavu_protocol::{
    ConfigFileError, Endpoint, LoopClosure, MapAck, MapStats, Match, NO_SEQ, NO_SESSION,
    ResponseHeader, StageStat, decision,
};
use dejavu_protocol::{Ports, PortsError, ProtocolError, QueryHeader, QueryKind, now_ns, status};

/// Why a connection, a wait or a query failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// A port or its service cannot be opened (the iceoryx2 config, a limit of the pipeline).
    #[error(transparent)]
    Ports(#[from] PortsError),
    /// A message from the mapper cannot be accepted (another protocol version, a bad field).
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// An iceoryx2 call failed.
    #[error("iceoryx2 {what}: {message}")]
    Ipc {
        /// What was being done.
        what: &'static str,
        /// What iceoryx2 said.
        message: String,
    },
    /// The mapper did not answer in time.
    #[error(
        "no answer from the mapper on '{service}' within {timeout:?} (is `dejavu up` running with system.prefix = '{prefix}'?)"
    )]
    Timeout {
        /// The query service.
        service: String,
        /// The pipeline's prefix.
        prefix: String,
        /// How long the client waited.
        timeout: Duration,
    },
    /// The mapper answered with an error status.
    #[error("mapper refused the query ({}): {message}", status::name(*status))]
    Refused {
        /// One of [`dejavu_protocol::status`].
        status: u32,
        /// The mapper's message.
        message: String,
    },
    /// The stream asked for is not one this connection subscribed to ([`Options`]).
    #[error("this connection did not subscribe to {stream} (see dejavu_client::Options)")]
    NotSubscribed {
        /// The stream (`closures`, `acks`, `candidates`).
        stream: &'static str,
    },
}

fn ipc(what: &'static str) -> impl FnOnce(&dyn std::fmt::Debug) -> ClientError {
    move |e| ClientError::Ipc { what, message: format!("{e:?}") }
}

/// A mapper's answer: the matches (nearest first) and the map statistics sent with every reply.
#[derive(Clone, Debug)]
pub struct Reply {
    /// The best matches, nearest first (none for statistics).
    pub matches: Vec<Match>,
    /// The map's statistics at the time of the answer.
    pub stats: MapStats,
    /// The per-stage latency summaries the mapper keeps: in the answer to [`Client::stats`]
    /// only (a k-NN query's answer carries none, which keeps its round trip short).
    pub stages: Vec<dejavu_telemetry::StageSummary>,
}

/// What a connection subscribes to (the query port is opened at the first query in any case).
#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Receive loop closures ([`Client::closures`]).
    pub closures: bool,
    /// Receive map acknowledgements ([`Client::acks`]).
    pub acks: bool,
    /// Receive rejected loop-closure candidates with their status ([`Client::candidates`]).
    pub candidates: bool,
    /// Let iceoryx2 catch SIGINT/SIGTERM and report them from [`Client::wait`]; false leaves
    /// them to the application.
    pub handle_signals: bool,
}

impl Options {
    /// Closures and acks, signals handled: what [`Client::connect`] opens.
    pub const ALL: Self =
        Self { closures: true, acks: true, candidates: false, handle_signals: true };
    /// Queries only: what [`Client::connect_queries`] opens.
    pub const QUERIES: Self =
        Self { closures: false, acks: false, candidates: false, handle_signals: true };
}

/// A connection to one pipeline (one `system.prefix`).
pub struct Client {
    ports: Ports,
    closures: Option<ClosureSubscriber>,
    acks: Option<AckSubscriber>,
    candidates: Option<ClosureSubscriber>,
    updates: IpcListener,
    /// Opened at the first query, so that a subscriber-only client takes no query slot.
    query: OnceCell<(QueryClient, IpcNotifier)>,
}

impl Client {
    /// Connects as node `name`, subscribed to closures and acks. Works before the services are
    /// up: closures published after this call are received.
    pub fn connect(endpoint: &Endpoint, name: &str) -> Result<Self, ClientError> {
        Self::connect_with(endpoint, name, Options::ALL)
    }

    /// Connects for queries and statistics only: no closure or ack subscriber.
    pub fn connect_queries(endpoint: &Endpoint, name: &str) -> Result<Self, ClientError> {
        Self::connect_with(endpoint, name, Options::QUERIES)
    }

    /// As [`Client::connect`]; with `handle_signals = false` iceoryx2 leaves SIGINT/SIGTERM to
    /// the application (then [`Client::wait`] never reports them).
    pub fn connect_with_signals(
        endpoint: &Endpoint,
        name: &str,
        handle_signals: bool,
    ) -> Result<Self, ClientError> {
        Self::connect_with(endpoint, name, Options { handle_signals, ..Options::ALL })
    }

    /// Connects as node `name` with the subscriptions of `opts`.
    pub fn connect_with(
        endpoint: &Endpoint,
        name: &str,
        opts: Options,
    ) -> Result<Self, ClientError> {
        let ports = Ports::with_signals(endpoint, name, opts.handle_signals)?;
        Ok(Self {
            closures: opts.closures.then(|| ports.closure_subscriber()).transpose()?,
            acks: opts.acks.then(|| ports.ack_subscriber()).transpose()?,
            candidates: opts.candidates.then(|| ports.candidate_subscriber()).transpose()?,
            updates: ports.listener(&ports.names.map_updates())?,
            query: OnceCell::new(),
            ports,
        })
    }

    /// The query port and its "request sent" notifier, opened on first use.
    fn query_port(&self) -> Result<&(QueryClient, IpcNotifier), ClientError> {
        if let Some(q) = self.query.get() {
            return Ok(q);
        }
        let q = (self.ports.query_client()?, self.ports.notifier(&self.ports.names.query_ready())?);
        Ok(self.query.get_or_init(|| q))
    }

    /// The pipeline this client is connected to.
    pub fn endpoint(&self) -> &Endpoint {
        &self.ports.endpoint
    }

    /// Sleeps until the mapper publishes something (closure, ack, response) or `timeout`
    /// passes. False when SIGINT/SIGTERM was received.
    pub fn wait(&self, timeout: Duration) -> Result<bool, ClientError> {
        self.wait_updates(timeout)?;
        Ok(self.ports.node.wait(Duration::ZERO).is_ok())
    }

    /// One wait on `map/updates`; a signal that interrupts it (a child's exit in `dejavu up`)
    /// ends the wait early, it is no error.
    fn wait_updates(&self, timeout: Duration) -> Result<(), ClientError> {
        match self.updates.timed_wait(|_| {}, timeout) {
            Ok(_) | Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(ipc("map/updates wait")(&e)),
        }
    }

    /// Loop closures received since the last call, in publication order.
    pub fn closures(&self) -> Result<Vec<LoopClosure>, ClientError> {
        let sub =
            self.closures.as_ref().ok_or(ClientError::NotSubscribed { stream: "closures" })?;
        let mut v = Vec::new();
        while let Some(s) = sub.receive().map_err(|e| ipc("closures receive")(&e))? {
            s.check_version()?;
            v.push(*s);
        }
        Ok(v)
    }

    /// Rejected loop-closure candidates received since the last call, in publication order:
    /// every tested frame that closed no loop, with its best place and why
    /// ([`LoopClosure::status`]). Needs [`Options::candidates`].
    pub fn candidates(&self) -> Result<Vec<LoopClosure>, ClientError> {
        let sub =
            self.candidates.as_ref().ok_or(ClientError::NotSubscribed { stream: "candidates" })?;
        let mut v = Vec::new();
        while let Some(s) = sub.receive().map_err(|e| ipc("candidates receive")(&e))? {
            s.check_version()?;
            v.push(*s);
        }
        Ok(v)
    }

    /// Map acknowledgements received since the last call.
    pub fn acks(&self) -> Result<Vec<MapAck>, ClientError> {
        let sub = self.acks.as_ref().ok_or(ClientError::NotSubscribed { stream: "acks" })?;
        let mut v = Vec::new();
        while let Some(s) = sub.receive().map_err(|e| ipc("acks receive")(&e))? {
            s.check_version()?;
            v.push(*s);
        }
        Ok(v)
    }

    fn request(
        &self,
        header: QueryHeader,
        descriptor: &[f32],
        timeout: Duration,
    ) -> Result<Reply, ClientError> {
        let (query, query_ready) = self.query_port()?;
        let mut req =
            query.loan_slice_uninit(descriptor.len()).map_err(|e| ipc("query loan")(&e))?;
        *req.user_header_mut() = header;
        let req = req.write_from_fn(|i| descriptor.get(i).copied().unwrap_or(0.0));
        let pending = req.send().map_err(|e| ipc("query send")(&e))?;
        query_ready.notify().map_err(|e| ipc("query notify")(&e))?;
        let deadline =
            now_ns().saturating_add(u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX));
        loop {
            if let Some(r) = pending.receive().map_err(|e| ipc("response receive")(&e))? {
                let h: ResponseHeader = *r.user_header();
                h.check_version()?;
                if h.status != status::OK {
                    return Err(ClientError::Refused {
                        status: h.status,
                        message: h.message.as_str().to_owned(),
                    });
                }
                return Ok(Reply {
                    matches: r.payload().to_vec(),
                    stats: h.stats,
                    stages: h.stages().iter().map(|s| (*s).into()).collect(),
                });
            }
            let now = now_ns();
            if now >= deadline {
                return Err(ClientError::Timeout {
                    service: self.ports.names.query(),
                    prefix: self.ports.names.prefix.clone(),
                    timeout,
                });
            }
            // the mapper notifies map/updates after each response
            self.wait_updates(Duration::from_nanos((deadline - now).min(50_000_000)))?;
        }
    }

    /// Best `k` matches of stored frame `seq` (frames within the exclusion window excluded).
    pub fn query_seq(&self, seq: u64, k: u32, timeout: Duration) -> Result<Reply, ClientError> {
        self.request(QueryHeader::new(QueryKind::BySeq, seq, k, 0), &[], timeout)
    }

    /// Best `k` matches of `descriptor` over the whole map ("where am I?").
    pub fn query_descriptor(
        &self,
        descriptor: &[f32],
        k: u32,
        timeout: Duration,
    ) -> Result<Reply, ClientError> {
        self.request(
            QueryHeader::new(QueryKind::ByDescriptor, 0, k, descriptor.len() as u32),
            descriptor,
            timeout,
        )
    }

    /// Map statistics and per-stage latency summaries.
    pub fn stats(&self, timeout: Duration) -> Result<Reply, ClientError> {
        self.request(QueryHeader::new(QueryKind::Stats, 0, 0, 0), &[], timeout)
    }
}
