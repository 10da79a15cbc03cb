//! The iceoryx2 transports, on iceoryx2's own API (iceoryx2 is what is measured, so no gecko
//! wrapper sits in between): `iceoryx2 (polling)` and `iceoryx2 (event, WaitSet)` send a
//! [`CommandSample`]; the size sweep sends `[u8]` slices of the plan's size, written in place
//! in the loaned shared memory.
//!
//! The receiver creates the services (deep subscriber buffer, safe overflow, no history) and
//! starts the sender, which opens them, waits for the subscriber, sends, and keeps its
//! publisher until the subscriber has left (the receiver may still hold its last sample).

use std::fmt::Debug;
use std::time::Duration;

use gecko_msgs::CommandSample;
use gecko_runtime::now_ns;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::Builder;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;

use super::link::{
    ice, read_header, send_paced, unique_tag, write_header, Collected, Collector, Plan, Rx, Tx,
    SLICE,
};
use super::peer::{from_peer, Kind, Launcher, SenderArgs};
use super::{IpcError, COMMAND_BYTES};

/// The iceoryx2 service type of every port here (inter-process).
type Ice = iceoryx2::service::ipc::Service;

/// The iceoryx2 sender waits this long for its subscriber to appear, and to leave \[ns\].
const PEER_WAIT_NS: u64 = 5_000_000_000;
/// Subscriber buffer of the iceoryx2 services, in messages (safe overflow beyond it): deep
/// enough that a receiver preempted for a few ms queues (and shows it) rather than loses ...
const SUBSCRIBER_BUFFER: usize = 256;
/// ... but at most this many bytes of buffered payload (1 MiB messages: 16 in the buffer).
const SUBSCRIBER_BUFFER_BYTES: usize = 16 << 20;

/// The subscriber buffer for `size`-byte messages.
fn subscriber_buffer(size: usize) -> usize {
    (SUBSCRIBER_BUFFER_BYTES / size.max(1)).clamp(8, SUBSCRIBER_BUFFER)
}

fn node_name(side: &str) -> String {
    format!("gecko-bench-{}-{side}", std::process::id())
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(ice("use the service name"))
}

/// The data service's settings, the same for every payload type.
fn configure<P: Debug + IceoryxSend + ZeroCopySend + ?Sized>(
    builder: Builder<P, (), Ice>,
    buffer: usize,
) -> Builder<P, (), Ice> {
    builder
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(buffer)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(4)
}

// ---------------------------------------------------------------------------------------------
// The receiver.

/// A subscriber the measurement reads.
trait Receive {
    /// The next message's (sequence number, stamp) and the time it was received, stamped
    /// right after `receive()` handed it over; None if there is none.
    fn next(&self) -> Result<Option<(u64, u64, u64)>, IpcError>;
}

/// The receiver's subscriber, with its service (dropped after it), for messages of `size`
/// bytes.
struct DataRx<P: Debug + IceoryxSend + ZeroCopySend + ?Sized + 'static> {
    subscriber: Subscriber<Ice, P, ()>,
    _service: PortFactory<Ice, P, ()>,
    size: usize,
}

impl<P: Debug + IceoryxSend + ZeroCopySend + ?Sized> DataRx<P> {
    fn new(service: PortFactory<Ice, P, ()>, buffer: usize, size: usize) -> Result<Self, IpcError> {
        let subscriber = service
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(ice("create the subscriber"))?;
        Ok(DataRx {
            subscriber,
            _service: service,
            size,
        })
    }
}

/// The `CommandSample` service `tag/data` and its subscriber.
fn command_rx(node: &Node<Ice>, tag: &str) -> Result<DataRx<CommandSample>, IpcError> {
    let builder = node
        .service_builder(&service_name(&format!("{tag}/data"))?)
        .publish_subscribe::<CommandSample>();
    let service = configure(builder, SUBSCRIBER_BUFFER)
        .create()
        .map_err(ice("create the data service"))?;
    DataRx::new(service, SUBSCRIBER_BUFFER, COMMAND_BYTES)
}

/// The `[u8]` service `tag/data` for `size`-byte slices and its subscriber.
fn slice_rx(node: &Node<Ice>, tag: &str, size: usize) -> Result<DataRx<[u8]>, IpcError> {
    let builder = node
        .service_builder(&service_name(&format!("{tag}/data"))?)
        .publish_subscribe::<[u8]>();
    let service = configure(builder, subscriber_buffer(size))
        .create()
        .map_err(ice("create the data service"))?;
    DataRx::new(service, subscriber_buffer(size), size)
}

impl Receive for DataRx<CommandSample> {
    #[inline]
    fn next(&self) -> Result<Option<(u64, u64, u64)>, IpcError> {
        let Some(s) = self.subscriber.receive().map_err(ice("receive"))? else {
            return Ok(None);
        };
        let t = now_ns();
        let p = s.payload();
        Ok(Some((p.seq, p.publish_ns, t)))
    }
}

impl Receive for DataRx<[u8]> {
    #[inline]
    fn next(&self) -> Result<Option<(u64, u64, u64)>, IpcError> {
        let Some(s) = self.subscriber.receive().map_err(ice("receive"))? else {
            return Ok(None);
        };
        let t = now_ns();
        // The header only: the payload stays in place, that is the point of zero-copy.
        let (stamp, seq) = read_header(s.payload(), self.size)?;
        Ok(Some((seq, stamp, t)))
    }
}

/// Busy-polls `receive()` for up to one slice, until a message arrives.
struct Polling<R>(R);

impl<R: Receive> Rx for Polling<R> {
    fn step(&mut self, c: &mut Collector) -> Result<(), IpcError> {
        let end = now_ns().saturating_add(SLICE.as_nanos() as u64);
        let mut empty = 0u32;
        loop {
            if let Some((seq, stamp, t)) = self.0.next()? {
                c.push(seq, stamp, t);
                return Ok(());
            }
            empty = empty.wrapping_add(1);
            // The clock every 256 empty polls only, so polling stays tight.
            if empty % 256 == 0 && now_ns() > end {
                return Ok(());
            }
            std::hint::spin_loop();
        }
    }
}

/// Sleeps in a WaitSet attached to the event listener for up to one slice; on a wake-up,
/// consumes the notifications and takes every message waiting.
struct Woken<'g, 'w, 'l> {
    data: DataRx<CommandSample>,
    listener: &'l Listener<Ice>,
    waitset: &'w WaitSet<Ice>,
    guard: &'g WaitSetGuard<'w, 'l, Ice>,
}

impl Rx for Woken<'_, '_, '_> {
    fn step(&mut self, c: &mut Collector) -> Result<(), IpcError> {
        let (data, listener, guard) = (&self.data, self.listener, self.guard);
        let mut failure = None;
        self.waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(guard) {
                        // Consume the notifications, or the WaitSet fires again at once.
                        let r = listener
                            .try_wait(|_| {})
                            .map_err(ice("read the listener"))
                            .and_then(|_| drain(data, c));
                        if let Err(e) = r {
                            failure = Some(e);
                            return CallbackProgression::Stop;
                        }
                    }
                    CallbackProgression::Continue
                },
                SLICE,
            )
            .map_err(ice("wait in the WaitSet"))?;
        if let Some(e) = failure {
            return Err(e);
        }
        // A message whose wake-up was merged into an earlier one (never seen, but cheap).
        drain(data, c)
    }
}

/// Hands every message waiting in `r` to `c`.
fn drain(r: &impl Receive, c: &mut Collector) -> Result<(), IpcError> {
    while let Some((seq, stamp, t)) = r.next()? {
        c.push(seq, stamp, t);
    }
    Ok(())
}

/// `iceoryx2 (polling)`.
pub(super) fn poll(plan: &Plan, launcher: &Launcher<'_>) -> Result<Collected, IpcError> {
    let tag = unique_tag();
    let node = gecko_runtime::make_node(&node_name("rx"))?;
    let data = command_rx(&node, &tag)?;
    let args = plan.sender_args(Kind::IcePoll, &tag);
    from_peer(plan, launcher, &args, Polling(data))
}

/// `iceoryx2 (event, WaitSet)`.
pub(super) fn event(plan: &Plan, launcher: &Launcher<'_>) -> Result<Collected, IpcError> {
    let tag = unique_tag();
    let node = gecko_runtime::make_node(&node_name("rx"))?;
    let data = command_rx(&node, &tag)?;
    let wake = node
        .service_builder(&service_name(&format!("{tag}/wake"))?)
        .event()
        .max_notifiers(1)
        .max_listeners(1)
        .max_nodes(4)
        .create()
        .map_err(ice("create the event service"))?;
    let listener = wake
        .listener_builder()
        .create()
        .map_err(ice("create the listener"))?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ice>()
        .map_err(ice("create the WaitSet"))?;
    let guard = waitset
        .attach_notification(&listener)
        .map_err(ice("attach the listener"))?;
    let rx = Woken {
        data,
        listener: &listener,
        waitset: &waitset,
        guard: &guard,
    };
    let args = plan.sender_args(Kind::IceEvent, &tag);
    from_peer(plan, launcher, &args, rx)
}

/// `iceoryx2 (polling) <size> B`.
pub(super) fn slice(plan: &Plan, launcher: &Launcher<'_>) -> Result<Collected, IpcError> {
    let tag = unique_tag();
    let node = gecko_runtime::make_node(&node_name("rx"))?;
    let data = slice_rx(&node, &tag, plan.size)?;
    let args = plan.sender_args(Kind::IceSlice, &tag);
    from_peer(plan, launcher, &args, Polling(data))
}

// ---------------------------------------------------------------------------------------------
// The sender.

/// Sends a `CommandSample` per message, and with an event, an event notification after it.
struct CommandTx<'a> {
    publisher: &'a Publisher<Ice, CommandSample, ()>,
    notifier: Option<&'a Notifier<Ice>>,
}

impl Tx for CommandTx<'_> {
    #[inline]
    fn send(&mut self, seq: u64, stamp: impl FnOnce() -> u64) -> Result<u64, IpcError> {
        let sample = self.publisher.loan_uninit().map_err(ice("loan"))?;
        let t = stamp();
        let sample = sample.write_payload(CommandSample {
            seq,
            publish_ns: t,
            ..CommandSample::default()
        });
        sample.send().map_err(ice("send"))?;
        if let Some(n) = self.notifier {
            n.notify().map_err(ice("notify"))?;
        }
        Ok(t)
    }
}

/// Sends a `size`-byte slice per message, every byte written in the loaned memory (the
/// zero-copy sender still fills its message).
struct SliceTx<'a> {
    publisher: &'a Publisher<Ice, [u8], ()>,
    size: usize,
}

impl Tx for SliceTx<'_> {
    #[inline]
    fn send(&mut self, seq: u64, stamp: impl FnOnce() -> u64) -> Result<u64, IpcError> {
        let fill = seq as u8;
        let mut sample = self
            .publisher
            .loan_slice_uninit(self.size)
            .map_err(ice("loan"))?
            .write_from_fn(|_| fill);
        let t = stamp();
        write_header(sample.payload_mut(), t, seq);
        sample.send().map_err(ice("send"))?;
        Ok(t)
    }
}

/// Waits until the service has a subscriber (`present`) or none any more (`!present`).
fn wait_subscribers(count: impl Fn() -> usize, present: bool) -> Result<(), IpcError> {
    let end = now_ns().saturating_add(PEER_WAIT_NS);
    while (count() > 0) != present {
        if now_ns() > end {
            return Err(IpcError::Timeout(if present {
                "waiting for the subscriber".into()
            } else {
                "waiting for the subscriber to leave".into()
            }));
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    Ok(())
}

/// The sender's run on an open service: waits for the subscriber, connects, sends every
/// message through `tx`, then keeps the publisher (and its samples) until the subscriber has
/// left.
fn publish<P: Debug + IceoryxSend + ZeroCopySend + ?Sized>(
    service: &PortFactory<Ice, P, ()>,
    publisher: &Publisher<Ice, P, ()>,
    tx: &mut impl Tx,
    a: &SenderArgs,
) -> Result<(), IpcError> {
    let subscribers = || service.dynamic_config().number_of_subscribers();
    wait_subscribers(subscribers, true)?;
    publisher
        .update_connections()
        .map_err(ice("connect to the subscriber"))?;
    send_paced(tx, a.total, a.period_ns)?;
    wait_subscribers(subscribers, false)
}

/// The sender of `iceoryx2 (polling)` and, with `event`, `iceoryx2 (event, WaitSet)`.
pub(super) fn send_command(a: &SenderArgs, event: bool) -> Result<(), IpcError> {
    let node = gecko_runtime::make_node(&node_name("tx"))?;
    let service = node
        .service_builder(&service_name(&format!("{}/data", a.target))?)
        .publish_subscribe::<CommandSample>()
        .open()
        .map_err(ice("open the data service"))?;
    let publisher = service
        .publisher_builder()
        .max_loaned_samples(1)
        .create()
        .map_err(ice("create the publisher"))?;
    let wake = if event {
        Some(
            node.service_builder(&service_name(&format!("{}/wake", a.target))?)
                .event()
                .open()
                .map_err(ice("open the event service"))?,
        )
    } else {
        None
    };
    let notifier = match &wake {
        Some(w) => Some(
            w.notifier_builder()
                .create()
                .map_err(ice("create the notifier"))?,
        ),
        None => None,
    };
    let mut tx = CommandTx {
        publisher: &publisher,
        notifier: notifier.as_ref(),
    };
    publish(&service, &publisher, &mut tx, a)
}

/// The sender of `iceoryx2 (polling) <size> B`.
pub(super) fn send_slice(a: &SenderArgs) -> Result<(), IpcError> {
    let node = gecko_runtime::make_node(&node_name("tx"))?;
    let service = node
        .service_builder(&service_name(&format!("{}/data", a.target))?)
        .publish_subscribe::<[u8]>()
        .open()
        .map_err(ice("open the data service"))?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(a.size)
        .max_loaned_samples(1)
        .create()
        .map_err(ice("create the publisher"))?;
    let mut tx = SliceTx {
        publisher: &publisher,
        size: a.size,
    };
    publish(&service, &publisher, &mut tx, a)
}
