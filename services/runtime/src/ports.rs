//! gecko's topics, typed: a [`Topic`] binds a service name to its payload, so a port of the
//! wrong type cannot be opened, and every process opens it with one set of QoS.
//!
//! Topics are latest-value: a subscriber that fell behind takes the newest sample (iceoryx2's
//! safe overflow; the real-time ports use a buffer of one) and reads the sample's own
//! timestamps, not its arrival order. Service names are `<prefix>/<topic>`, so two stacks (or
//! two tests) with different prefixes run side by side without meeting.

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use gecko_msgs::{CommandSample, HealthSample, LinkSample, StateSample, TruthSample};

/// A gecko topic: the last part of its service name and the one payload type it carries.
pub trait Topic {
    /// The payload.
    type Payload: ZeroCopySend + std::fmt::Debug + Copy + 'static;
    /// The last part of the service name.
    const NAME: &'static str;
    /// How many publishers may send on it at once.
    const MAX_PUBLISHERS: usize = 2;
}

/// gecko's topics.
pub mod topic {
    use super::*;

    /// `<prefix>/state`: [`StateSample`], from the plant or the bridge.
    #[derive(Debug, Clone, Copy)]
    pub struct State;
    impl Topic for State {
        type Payload = StateSample;
        const NAME: &'static str = "state";
    }

    /// `<prefix>/command`: [`CommandSample`], from the controller.
    #[derive(Debug, Clone, Copy)]
    pub struct Command;
    impl Topic for Command {
        type Payload = CommandSample;
        const NAME: &'static str = "command";
    }

    /// `<prefix>/truth`: [`TruthSample`], from the plant.
    #[derive(Debug, Clone, Copy)]
    pub struct Truth;
    impl Topic for Truth {
        type Payload = TruthSample;
        const NAME: &'static str = "truth";
    }

    /// `<prefix>/health`: [`HealthSample`], from every process.
    #[derive(Debug, Clone, Copy)]
    pub struct Health;
    impl Topic for Health {
        type Payload = HealthSample;
        const NAME: &'static str = "health";
        const MAX_PUBLISHERS: usize = 8;
    }

    /// `<prefix>/link`: [`LinkSample`], from the MAVLink bridge.
    #[derive(Debug, Clone, Copy)]
    pub struct Link;
    impl Topic for Link {
        type Payload = LinkSample;
        const NAME: &'static str = "link";
    }
}

/// The largest buffer a subscriber may ask for: recorders keep every sample of a run, the
/// real-time ports ask for one (latest value).
pub const MAX_BUFFER: usize = 4096;

/// Why a node, a topic or a port could not be opened or used. iceoryx2's own errors are kept
/// as their text (their types differ per call), with what gecko was doing.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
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
    /// Loaning, sending or receiving a sample failed.
    #[error("{op} on {service}: {reason}")]
    Io {
        /// What failed: "loan", "send", "receive", "update connections".
        op: &'static str,
        /// The topic's last name part.
        service: &'static str,
        /// iceoryx2's reason.
        reason: String,
    },
    /// A start-up check failed.
    #[error(transparent)]
    Preflight(#[from] crate::preflight::PreflightError),
}

/// Routes iceoryx2's own log through `tracing` at errors only (its warning level
/// reports a missing config file on every start).
pub fn quiet_iceoryx2() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// An iceoryx2 node of this process.
pub type IpcNode = Node<ipc::Service>;

/// Creates this process's node, after the start-up checks ([`crate::preflight::check`]) so
/// that a full /dev/shm or another user's directories give a clear error. Creating a node
/// also removes the resources of dead nodes (a process killed with SIGKILL), so a restarted
/// process can reopen its services.
pub fn make_node(name: &str) -> Result<IpcNode, PortError> {
    quiet_iceoryx2();
    crate::preflight::check()?;
    let node_name = NodeName::new(name).map_err(|e| PortError::Name {
        name: name.into(),
        reason: format!("{e:?}"),
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|e| PortError::Open {
            what: format!("node {name}"),
            reason: format!("{e:?}"),
        })
}

/// Opens (or creates) `<prefix>/<topic>` with gecko's QoS: latest-value (safe overflow,
/// history 1), room for recorders (buffers up to [`MAX_BUFFER`]).
pub fn open_topic<T: Topic>(
    node: &IpcNode,
    prefix: &str,
) -> Result<PortFactory<ipc::Service, T::Payload, ()>, PortError> {
    let name = format!("{prefix}/{}", T::NAME);
    let service_name = ServiceName::new(&name).map_err(|e| PortError::Name {
        name: name.clone(),
        reason: format!("{e:?}"),
    })?;
    node.service_builder(&service_name)
        .publish_subscribe::<T::Payload>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(MAX_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .history_size(1)
        .max_publishers(T::MAX_PUBLISHERS)
        .max_subscribers(8)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| PortError::Open {
            what: format!("service {name}"),
            reason: format!("{e:?}"),
        })
}

/// A gecko publisher of `T`.
pub struct Publisher<T: Topic> {
    port: iceoryx2::port::publisher::Publisher<ipc::Service, T::Payload, ()>,
}

/// A gecko subscriber of `T`.
pub struct Subscriber<T: Topic> {
    port: iceoryx2::port::subscriber::Subscriber<ipc::Service, T::Payload, ()>,
}

fn open_error<T: Topic>(what: &str, prefix: &str, e: impl std::fmt::Debug) -> PortError {
    PortError::Open {
        what: format!("{what} on {prefix}/{}", T::NAME),
        reason: format!("{e:?}"),
    }
}

fn io_error<T: Topic>(op: &'static str, e: impl std::fmt::Debug) -> PortError {
    PortError::Io {
        op,
        service: T::NAME,
        reason: format!("{e:?}"),
    }
}

/// Opens `<prefix>/<topic>` and creates this process's publisher on it (one sample on loan at
/// a time: each is written and sent at once).
pub fn publisher<T: Topic>(node: &IpcNode, prefix: &str) -> Result<Publisher<T>, PortError> {
    let port = open_topic::<T>(node, prefix)?
        .publisher_builder()
        .max_loaned_samples(1)
        .create()
        .map_err(|e| open_error::<T>("publisher", prefix, e))?;
    Ok(Publisher { port })
}

/// Opens `<prefix>/<topic>` and creates a subscriber with `buffer` samples: 1 for the
/// real-time ports (latest value), up to [`MAX_BUFFER`] for recorders.
pub fn subscriber<T: Topic>(
    node: &IpcNode,
    prefix: &str,
    buffer: usize,
) -> Result<Subscriber<T>, PortError> {
    let port = open_topic::<T>(node, prefix)?
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| open_error::<T>("subscriber", prefix, e))?;
    Ok(Subscriber { port })
}

impl<T: Topic> Publisher<T> {
    /// Sends one sample: loaned, written in place and sent (no allocation, never blocks).
    pub fn publish(&self, sample: T::Payload) -> Result<(), PortError> {
        let loaned = self
            .port
            .loan_uninit()
            .map_err(|e| io_error::<T>("loan", e))?;
        loaned
            .write_payload(sample)
            .send()
            .map_err(|e| io_error::<T>("send", e))?;
        Ok(())
    }

    /// Offers the history sample again to subscribers that connected since the last send.
    pub fn update_connections(&self) -> Result<(), PortError> {
        self.port
            .update_connections()
            .map_err(|e| io_error::<T>("update connections", e))
    }
}

/// A received sample, the publisher it came from and when it was taken.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Received<P> {
    /// The payload.
    pub payload: P,
    /// The publisher's id (a restarted process is a new publisher).
    pub origin: u128,
    /// When this process took it from the port \[ns\].
    pub received_ns: u64,
}

impl<T: Topic> Subscriber<T> {
    /// The next buffered sample, if any (never blocks).
    pub fn receive(&self) -> Result<Option<Received<T::Payload>>, PortError> {
        match self.port.receive() {
            Ok(Some(sample)) => Ok(Some(Received {
                payload: *sample.payload(),
                origin: sample.origin().value(),
                received_ns: crate::now_ns(),
            })),
            Ok(None) => Ok(None),
            Err(e) => Err(io_error::<T>("receive", e)),
        }
    }

    /// Whether a publisher is connected to this subscriber's service.
    pub fn has_samples(&self) -> Result<bool, PortError> {
        self.port
            .has_samples()
            .map_err(|e| io_error::<T>("receive", e))
    }
}
