//! Opening gecko's topics with one set of QoS, so that every process agrees.

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

/// gecko's topics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    /// [`crate::StateSample`], from the plant or the bridge.
    State,
    /// [`crate::CommandSample`], from the controller.
    Command,
    /// [`crate::TruthSample`], from the plant.
    Truth,
    /// [`crate::HealthSample`], from every process.
    Health,
    /// [`crate::LinkSample`], from the MAVLink bridge.
    Link,
}

impl Topic {
    /// The last part of the service name.
    pub fn name(self) -> &'static str {
        match self {
            Topic::State => "state",
            Topic::Command => "command",
            Topic::Truth => "truth",
            Topic::Health => "health",
            Topic::Link => "link",
        }
    }
}

/// The largest buffer a subscriber may ask for: recorders keep every sample of a run, the
/// real-time ports ask for one (latest value).
pub const MAX_BUFFER: usize = 4096;

/// Why a node or a topic could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum TopicError {
    /// The service name is not valid (non-ASCII prefix, too long).
    #[error("invalid service name {name:?}: {reason}")]
    Name {
        /// The name.
        name: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// iceoryx2 refused (shared memory full, a service of another user or with other QoS).
    #[error("cannot open {what}: {reason}")]
    Open {
        /// What was being opened.
        what: String,
        /// iceoryx2's reason.
        reason: String,
    },
}

/// Routes iceoryx2's own log through `tracing` at errors only (its warning level
/// reports a missing config file on every start).
pub fn quiet_iceoryx2() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// Creates this process's node. Creating a node also removes the resources of dead nodes
/// (a process killed with SIGKILL), so a restarted process can reopen its services.
pub fn make_node(name: &str) -> Result<Node<ipc::Service>, TopicError> {
    let node_name = NodeName::new(name).map_err(|e| TopicError::Name {
        name: name.into(),
        reason: format!("{e:?}"),
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|e| TopicError::Open {
            what: format!("node {name}"),
            reason: format!("{e:?}"),
        })
}

/// Opens (or creates) `<prefix>/<topic>` for payload `T` with gecko's QoS: latest-value
/// (safe overflow, history 1), room for recorders (buffers up to [`MAX_BUFFER`]).
pub fn open_topic<T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<ipc::Service>,
    prefix: &str,
    topic: Topic,
) -> Result<PortFactory<ipc::Service, T, ()>, TopicError> {
    let name = format!("{prefix}/{}", topic.name());
    let service_name = ServiceName::new(&name).map_err(|e| TopicError::Name {
        name: name.clone(),
        reason: format!("{e:?}"),
    })?;
    let publishers = if topic == Topic::Health { 8 } else { 2 };
    node.service_builder(&service_name)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(MAX_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .history_size(1)
        .max_publishers(publishers)
        .max_subscribers(8)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| TopicError::Open {
            what: format!("service {name}"),
            reason: format!("{e:?}"),
        })
}

/// A gecko publisher of `T`.
pub type Publisher<T> = iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>;
/// A gecko subscriber of `T`.
pub type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>;

fn port_error(what: &str, prefix: &str, topic: Topic, e: impl std::fmt::Debug) -> TopicError {
    TopicError::Open {
        what: format!("{what} on {prefix}/{}", topic.name()),
        reason: format!("{e:?}"),
    }
}

/// Opens `<prefix>/<topic>` and creates this process's publisher on it (one sample on loan at
/// a time: each is written and sent at once).
pub fn publisher<T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<ipc::Service>,
    prefix: &str,
    topic: Topic,
) -> Result<Publisher<T>, TopicError> {
    open_topic::<T>(node, prefix, topic)?
        .publisher_builder()
        .max_loaned_samples(1)
        .create()
        .map_err(|e| port_error("publisher", prefix, topic, e))
}

/// Opens `<prefix>/<topic>` and creates a subscriber with `buffer` samples: 1 for the
/// real-time ports (latest value), up to [`MAX_BUFFER`] for recorders.
pub fn subscriber<T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<ipc::Service>,
    prefix: &str,
    topic: Topic,
    buffer: usize,
) -> Result<Subscriber<T>, TopicError> {
    open_topic::<T>(node, prefix, topic)?
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| port_error("subscriber", prefix, topic, e))
}
