//! Open-or-create helpers for every service, with the settings taken from one
//! [`TransportConfig`](crate::TransportConfig). Every process goes through these, so the
//! settings of a service are the same in each of them.

use std::path::Path;

use iceoryx2::node::NodeState;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{client::Client, server::Server};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};

use crate::endpoint::Endpoint;
use crate::messages::*;
use crate::names::Names;

/// The iceoryx2 service type every dejavu process uses: inter-process, single-threaded ports.
pub type Ipc = ipc::Service;

/// Ingest's publisher of frames.
pub type FramePublisher = Publisher<Ipc, [u8], FrameHeader>;
/// The extractor's subscriber of frames.
pub type FrameSubscriber = Subscriber<Ipc, [u8], FrameHeader>;
/// The extractor's publisher of descriptors.
pub type DescriptorPublisher = Publisher<Ipc, [f32], DescriptorHeader>;
/// The mapper's subscriber of descriptors.
pub type DescriptorSubscriber = Subscriber<Ipc, [f32], DescriptorHeader>;
/// The mapper's publisher of loop-closure decisions (closures and candidates).
pub type ClosurePublisher = Publisher<Ipc, LoopClosure, ()>;
/// A client's subscriber of loop-closure decisions.
pub type ClosureSubscriber = Subscriber<Ipc, LoopClosure, ()>;
/// The mapper's publisher of acks.
pub type AckPublisher = Publisher<Ipc, MapAck, ()>;
/// A subscriber of acks (clients, the supervisor, the extractor).
pub type AckSubscriber = Subscriber<Ipc, MapAck, ()>;
/// A client's port of the map's queries.
pub type QueryClient = Client<Ipc, [f32], QueryHeader, [Match], ResponseHeader>;
/// The mapper's port that answers the queries.
pub type QueryServer = Server<Ipc, [f32], QueryHeader, [Match], ResponseHeader>;
/// A port that sends events.
pub type IpcNotifier = Notifier<Ipc>;
/// A port that waits for events.
pub type IpcListener = Listener<Ipc>;
type QueryFactory = request_response::PortFactory<Ipc, [f32], QueryHeader, [Match], ResponseHeader>;

/// Why a port or its service cannot be opened.
#[derive(Debug, thiserror::Error)]
pub enum PortsError {
    /// The iceoryx2 configuration file cannot be used.
    #[error("iceoryx2 config {path}: {message}")]
    Iceoryx2Config {
        /// The file.
        path: String,
        /// What is wrong with it.
        message: String,
    },
    /// The process's iceoryx2 node cannot be created.
    #[error("iceoryx2 node '{node}': {message}")]
    Node {
        /// The node's name.
        node: String,
        /// What iceoryx2 said.
        message: String,
    },
    /// A service or one of its ports cannot be opened or created.
    #[error("service '{service}': cannot {what}: {message}")]
    Service {
        /// The service's name.
        service: String,
        /// What was being done (`create publisher`, ...).
        what: &'static str,
        /// What iceoryx2 said, with the config key to change where a limit was hit.
        message: String,
    },
}

fn serr(service: &str, what: &'static str) -> impl FnOnce(&dyn core::fmt::Debug) -> PortsError {
    let service = service.to_owned();
    move |e| {
        let message = format!("{e:?}");
        match limit_hint(&message) {
            Some(hint) => {
                PortsError::Service { service, what, message: format!("{message}: {hint}") }
            }
            None => PortsError::Service { service, what, message },
        }
    }
}

/// Ports of each client-facing service kept beyond `transport.max_clients` for `dejavu up`
/// itself (its closure watcher, its start-up probe and its final statistics).
pub const SUPERVISOR_PORTS: usize = 2;

/// Which configured limit an iceoryx2 refusal hit, in the config's words.
fn limit_hint(message: &str) -> Option<&'static str> {
    const FULL: [&str; 5] = [
        "ExceedsMaxSupportedSubscribers",
        "ExceedsMaxSupportedClients",
        "ExceedsMaxSupportedListeners",
        "ExceedsMaxSupportedNotifiers",
        "ExceedsMaxNumberOfNodes",
    ];
    if FULL.iter().any(|k| message.contains(k)) {
        Some(
            "every slot is taken: the pipeline admits transport.max_clients clients at once \
             (watch, query, stats; plus what dejavu up keeps for itself); raise \
             transport.max_clients in the pipeline's config and restart it",
        )
    } else if message.contains("DoesNotSupportRequestedAmountOf") {
        Some(
            "the running pipeline was started with other limits: connect with the pipeline's \
             own config (transport.max_clients must be the same)",
        )
    } else {
        None
    }
}

macro_rules! tryp {
    ($e:expr, $service:expr, $what:expr) => {
        $e.map_err(|e| serr($service, $what)(&e))?
    };
}

/// Loads the iceoryx2 configuration file given in the dejavu config (never a lookup from cwd),
/// with its root in this user's private runtime folder ([`crate::runtime::dir`]`/iceoryx2/`,
/// mode 0700) and its shared-memory names prefixed with the user's uid and a tag of that root,
/// whatever the file says: another user can neither read the node and service files nor collide
/// with the segments (docs/SECURITY.md).
pub fn iceoryx2_config(path: &Path) -> Result<iceoryx2::config::Config, PortsError> {
    let shown = path.display().to_string();
    let fail = |message: String| PortsError::Iceoryx2Config { path: shown.clone(), message };
    let fp =
        FilePath::new(shown.as_bytes()).map_err(|e| fail(format!("not a valid path: {e:?}")))?;
    if !path.is_file() {
        return Err(fail("file not found".into()));
    }
    let mut c = iceoryx2::config::Config::from_file(&fp).map_err(|e| fail(format!("{e:?}")))?;
    let runtime = crate::runtime::dir().map_err(|e| fail(e.to_string()))?;
    let root = runtime.join("iceoryx2");
    let uid = crate::runtime::euid();
    crate::runtime::private_dir(&root).map_err(|e| fail(e.to_string()))?;
    let root = format!("{}/", root.display());
    let ice_root = iceoryx2::prelude::Path::new(root.as_bytes())
        .map_err(|e| fail(format!("iceoryx2 root {root}: {e:?}")))?;
    c.global.set_root_path(&ice_root);
    // shared-memory names live in one flat namespace (/dev/shm): keyed by user and root, so
    // that neither another user's pipelines nor a pipeline under another runtime folder collide
    let prefix = format!("{}u{uid}_{:08x}_", c.global.prefix, fnv1a(root.as_bytes()));
    c.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| fail(format!("global.prefix {prefix}: {e:?}")))?;
    Ok(c)
}

/// Removes the resources of nodes (processes) that died without cleaning up, e.g. after
/// `kill -9`. Returns (cleaned, failed).
pub fn cleanup_dead_nodes(config: &iceoryx2::config::Config) -> (usize, usize) {
    let (mut cleaned, mut failed) = (0, 0);
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            match view.try_remove_stale_resources() {
                Ok(_) => cleaned += 1,
                Err(_) => failed += 1,
            }
        }
        CallbackProgression::Continue
    });
    (cleaned, failed)
}

/// 32-bit FNV-1a: a short, stable tag of a path.
fn fnv1a(bytes: &[u8]) -> u32 {
    bytes.iter().fold(0x811c_9dc5, |h, &b| (h ^ u32::from(b)).wrapping_mul(0x0100_0193))
}

/// One process's connection to a pipeline: its node, the service names and the settings.
pub struct Ports {
    /// This process's iceoryx2 node.
    pub node: Node<Ipc>,
    /// The pipeline's service names.
    pub names: Names,
    /// The pipeline connected to.
    pub endpoint: Endpoint,
}

impl Ports {
    /// Creates the node `node_name` with the iceoryx2 config named in `endpoint`.
    /// SIGINT/SIGTERM are caught by iceoryx2 and reported by waits as termination requests.
    pub fn new(endpoint: &Endpoint, node_name: &str) -> Result<Self, PortsError> {
        Self::with_signals(endpoint, node_name, true)
    }

    /// As [`Ports::new`]; with `handle_signals = false` iceoryx2 leaves SIGINT/SIGTERM alone
    /// (for a process with its own signal handling, like the `dejavu up` supervisor).
    pub fn with_signals(
        endpoint: &Endpoint,
        node_name: &str,
        handle_signals: bool,
    ) -> Result<Self, PortsError> {
        let ice = iceoryx2_config(&endpoint.iceoryx2_config)?;
        let nerr = |message: String| PortsError::Node { node: node_name.to_owned(), message };
        let name = NodeName::new(node_name).map_err(|e| nerr(format!("bad name: {e:?}")))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&ice)
            .signal_handling_mode(if handle_signals {
                SignalHandlingMode::HandleTerminationRequests
            } else {
                SignalHandlingMode::Disabled
            })
            .create::<Ipc>()
            .map_err(|e| nerr(format!("{e:?}")))?;
        Ok(Self { node, names: Names::new(endpoint.prefix.clone()), endpoint: endpoint.clone() })
    }

    fn sname(name: &str) -> Result<ServiceName, PortsError> {
        ServiceName::new(name).map_err(|e| serr(name, "name")(&e))
    }

    fn max_nodes(&self) -> usize {
        self.endpoint.transport.max_clients + 8
    }

    /// Client ports of a client-facing service: the configured clients and `dejavu up`'s own.
    fn client_ports(&self) -> usize {
        self.endpoint.transport.max_clients + SUPERVISOR_PORTS
    }

    /// A WaitSet that returns on SIGINT / SIGTERM.
    pub fn waitset(&self) -> Result<WaitSet<Ipc>, PortsError> {
        WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Ipc>()
            .map_err(|e| serr("waitset", "create")(&e))
    }

    /// The event service `name` (open or create), sized for the pipeline's clients.
    pub fn event(&self, name: &str) -> Result<event::PortFactory<Ipc>, PortsError> {
        let n = self.endpoint.transport.max_clients + 8;
        Ok(tryp!(
            self.node
                .service_builder(&Self::sname(name)?)
                .event()
                .max_nodes(self.max_nodes())
                .max_listeners(n)
                .max_notifiers(n)
                .open_or_create(),
            name,
            "open or create event service"
        ))
    }

    /// A notifier on the event service `name`.
    pub fn notifier(&self, name: &str) -> Result<IpcNotifier, PortsError> {
        Ok(tryp!(self.event(name)?.notifier_builder().create(), name, "create notifier"))
    }

    /// A listener on the event service `name`.
    pub fn listener(&self, name: &str) -> Result<IpcListener, PortsError> {
        Ok(tryp!(self.event(name)?.listener_builder().create(), name, "create listener"))
    }

    fn frames(&self) -> Result<publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>, PortsError> {
        let t = &self.endpoint.transport;
        let name = self.names.frames();
        Ok(tryp!(
            self.node
                .service_builder(&Self::sname(&name)?)
                .publish_subscribe::<[u8]>()
                .user_header::<FrameHeader>()
                .max_publishers(2)
                .max_subscribers(4)
                .max_nodes(self.max_nodes())
                .history_size(0)
                .subscriber_max_buffer_size(t.frame_buffer)
                .subscriber_max_borrowed_samples(2)
                .enable_safe_overflow(true)
                .open_or_create(),
            &name,
            "open or create"
        ))
    }

    /// Ingest's frame publisher (`{prefix}/frames`): slices up to `transport.max_frame_*`.
    pub fn frame_publisher(&self) -> Result<FramePublisher, PortsError> {
        let name = self.names.frames();
        Ok(tryp!(
            self.frames()?
                .publisher_builder()
                .initial_max_slice_len(self.endpoint.transport.max_frame_bytes())
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(2)
                .create(),
            &name,
            "create publisher"
        ))
    }

    /// The extractor's frame subscriber, buffering `transport.frame_buffer` frames.
    pub fn frame_subscriber(&self) -> Result<FrameSubscriber, PortsError> {
        let name = self.names.frames();
        Ok(tryp!(
            self.frames()?
                .subscriber_builder()
                .buffer_size(self.endpoint.transport.frame_buffer)
                .create(),
            &name,
            "create subscriber"
        ))
    }

    fn descriptors(
        &self,
    ) -> Result<publish_subscribe::PortFactory<Ipc, [f32], DescriptorHeader>, PortsError> {
        let t = &self.endpoint.transport;
        let name = self.names.descriptors();
        Ok(tryp!(
            self.node
                .service_builder(&Self::sname(&name)?)
                .publish_subscribe::<[f32]>()
                .user_header::<DescriptorHeader>()
                .max_publishers(4)
                .max_subscribers(4)
                .max_nodes(self.max_nodes())
                .history_size(t.descriptor_history)
                .subscriber_max_buffer_size(t.descriptor_buffer)
                .subscriber_max_borrowed_samples(2)
                .enable_safe_overflow(true)
                .open_or_create(),
            &name,
            "open or create"
        ))
    }

    /// The extractor's descriptor publisher (`{prefix}/descriptors`).
    pub fn descriptor_publisher(&self) -> Result<DescriptorPublisher, PortsError> {
        let name = self.names.descriptors();
        Ok(tryp!(
            self.descriptors()?
                .publisher_builder()
                .initial_max_slice_len(self.endpoint.transport.max_descriptor_dim)
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(2)
                .create(),
            &name,
            "create publisher"
        ))
    }

    /// The mapper's descriptor subscriber, buffering `transport.descriptor_buffer` descriptors.
    pub fn descriptor_subscriber(&self) -> Result<DescriptorSubscriber, PortsError> {
        let name = self.names.descriptors();
        Ok(tryp!(
            self.descriptors()?
                .subscriber_builder()
                .buffer_size(self.endpoint.transport.descriptor_buffer)
                .create(),
            &name,
            "create subscriber"
        ))
    }

    fn small<T: core::fmt::Debug + ZeroCopySend>(
        &self,
        name: &str,
    ) -> Result<publish_subscribe::PortFactory<Ipc, T, ()>, PortsError> {
        let t = &self.endpoint.transport;
        Ok(tryp!(
            self.node
                .service_builder(&Self::sname(name)?)
                .publish_subscribe::<T>()
                .max_publishers(2)
                .max_subscribers(self.client_ports())
                .max_nodes(self.max_nodes())
                .history_size(t.client_history)
                .subscriber_max_buffer_size(t.client_buffer)
                .subscriber_max_borrowed_samples(2)
                .enable_safe_overflow(true)
                .open_or_create(),
            name,
            "open or create"
        ))
    }

    /// The mapper's publisher of accepted closures (`{prefix}/closures`).
    pub fn closure_publisher(&self) -> Result<ClosurePublisher, PortsError> {
        self.decision_publisher(&self.names.closures())
    }

    /// A subscriber of accepted closures, with the clients' buffer.
    pub fn closure_subscriber(&self) -> Result<ClosureSubscriber, PortsError> {
        self.decision_subscriber(&self.names.closures())
    }

    /// Publisher of rejected candidates (`{prefix}/candidates`, the closures' message type).
    pub fn candidate_publisher(&self) -> Result<ClosurePublisher, PortsError> {
        self.decision_publisher(&self.names.candidates())
    }

    /// A subscriber of rejected candidates (`{prefix}/candidates`), with the clients' buffer.
    pub fn candidate_subscriber(&self) -> Result<ClosureSubscriber, PortsError> {
        self.decision_subscriber(&self.names.candidates())
    }

    /// A publisher of `LoopClosure` decisions on `name` (closures or rejected candidates).
    fn decision_publisher(&self, name: &str) -> Result<ClosurePublisher, PortsError> {
        Ok(tryp!(
            self.small::<LoopClosure>(name)?.publisher_builder().create(),
            name,
            "create publisher"
        ))
    }

    /// A subscriber of `LoopClosure` decisions on `name`, with the clients' buffer.
    fn decision_subscriber(&self, name: &str) -> Result<ClosureSubscriber, PortsError> {
        Ok(tryp!(
            self.small::<LoopClosure>(name)?
                .subscriber_builder()
                .buffer_size(self.endpoint.transport.client_buffer)
                .create(),
            name,
            "create subscriber"
        ))
    }

    /// The mapper's ack publisher (`{prefix}/acks`).
    pub fn ack_publisher(&self) -> Result<AckPublisher, PortsError> {
        let name = self.names.acks();
        Ok(tryp!(
            self.small::<MapAck>(&name)?.publisher_builder().create(),
            &name,
            "create publisher"
        ))
    }

    /// A subscriber of acks, with the clients' buffer.
    pub fn ack_subscriber(&self) -> Result<AckSubscriber, PortsError> {
        let name = self.names.acks();
        Ok(tryp!(
            self.small::<MapAck>(&name)?
                .subscriber_builder()
                .buffer_size(self.endpoint.transport.client_buffer)
                .create(),
            &name,
            "create subscriber"
        ))
    }

    fn query(&self) -> Result<QueryFactory, PortsError> {
        let name = self.names.query();
        Ok(tryp!(
            self.node
                .service_builder(&Self::sname(&name)?)
                .request_response::<[f32], [Match]>()
                .request_user_header::<QueryHeader>()
                .response_user_header::<ResponseHeader>()
                .max_servers(2)
                .max_clients(self.client_ports())
                .max_nodes(self.max_nodes())
                .max_active_requests_per_client(2)
                .max_response_buffer_size(2)
                .enable_safe_overflow_for_requests(true)
                .enable_safe_overflow_for_responses(true)
                .open_or_create(),
            &name,
            "open or create"
        ))
    }

    /// A client of the map's queries (`{prefix}/map/query`).
    pub fn query_client(&self) -> Result<QueryClient, PortsError> {
        let name = self.names.query();
        Ok(tryp!(
            self.query()?
                .client_builder()
                .initial_max_slice_len(self.endpoint.transport.max_descriptor_dim)
                .allocation_strategy(AllocationStrategy::Static)
                .create(),
            &name,
            "create client"
        ))
    }

    /// The map's query server, answering at most `max_matches` matches per query
    /// (`mapper.k_max`).
    pub fn query_server(&self, max_matches: usize) -> Result<QueryServer, PortsError> {
        let name = self.names.query();
        Ok(tryp!(
            self.query()?
                .server_builder()
                .initial_max_slice_len(max_matches)
                .allocation_strategy(AllocationStrategy::Static)
                .create(),
            &name,
            "create server"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_iceoryx2_config_loads() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/iceoryx2.toml");
        let c = iceoryx2_config(&p).expect("configs/iceoryx2.toml loads");
        assert!(c.global.node.cleanup_dead_nodes_on_creation);
        let root = c.global.root_path().to_string();
        let runtime = crate::runtime::dir().expect("runtime folder");
        assert_eq!(root, format!("{}/", runtime.join("iceoryx2").display()));
        let uid = crate::runtime::euid();
        let tag = format!("u{uid}_{:08x}_", fnv1a(root.as_bytes()));
        assert!(c.global.prefix.to_string().ends_with(&tag), "{}", c.global.prefix);
        let e = iceoryx2_config(Path::new("/nonexistent/iceoryx2.toml")).expect_err("missing file");
        assert!(e.to_string().contains("/nonexistent/iceoryx2.toml"), "{e}");
    }

    #[test]
    fn a_full_service_names_the_limit() {
        let e = serr("p/closures", "create subscriber")(&"ExceedsMaxSupportedSubscribers");
        assert!(e.to_string().contains("transport.max_clients"), "{e}");
        let e = serr("p/map/query", "open or create")(&"DoesNotSupportRequestedAmountOfClients");
        assert!(e.to_string().contains("transport.max_clients"), "{e}");
        let e = serr("p/closures", "open or create")(&"IncompatibleTypes");
        assert!(!e.to_string().contains("max_clients"), "{e}");
    }
}
