//! The in-process transports, a sender thread and a receiver thread of this process driven by
//! the same loops as the process transports: `crossbeam channel (threads)` (`bounded(1)`, the
//! sender waits until its previous message was taken) and `atomic (threads, floor)` (one
//! `AtomicU64` holding the stamp, 0 as the hand-back).
//!
//! When the receiver stops (done, partial or failed) it raises the shared stop flag, and the
//! sender, wherever it waits, gives up: a sender's error after that is a consequence, and the
//! receiver's result is the one reported. A sender that fails first (it cannot pin) is the
//! cause, and its error is reported.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::time::Duration;

use crossbeam_channel::RecvTimeoutError;
use gecko_msgs::CommandSample;
use gecko_runtime::now_ns;

use super::link::{
    collect, io, pin, send_paced, spin_for, Collected, Collector, Plan, Rx, SenderStatus, Tx,
    FIRST_TIMEOUT_NS, SLICE,
};
use super::IpcError;

/// The sender thread runs ...
const RUNNING: u8 = 0;
/// ... has sent everything, or stopped because the receiver did ...
const DONE: u8 = 1;
/// ... or failed on its own.
const FAILED: u8 = 2;

/// What the two threads of one measurement share.
struct Link {
    /// Set by the receiver when it stops.
    stop: AtomicBool,
    /// The sender thread's state: [`RUNNING`], [`DONE`] or [`FAILED`].
    sender: AtomicU8,
}

impl Link {
    fn new() -> Link {
        Link {
            stop: AtomicBool::new(false),
            sender: AtomicU8::new(RUNNING),
        }
    }
}

impl SenderStatus for &AtomicU8 {
    fn ended(&mut self) -> Option<Result<(), String>> {
        match self.load(Ordering::Acquire) {
            RUNNING => None,
            DONE => Some(Ok(())),
            _ => Some(Err("the sender thread failed".into())),
        }
    }
}

/// Runs `tx` under [`send_paced`] on a sender thread and `rx` under [`collect`] on a receiver
/// thread, each pinned as the plan says; returns what the receiver measured, or the error of
/// the thread that failed first.
fn on_threads<T: Tx + Send, R: Rx + Send>(
    plan: &Plan,
    link: &Link,
    tx: T,
    rx: R,
) -> Result<Collected, IpcError> {
    std::thread::scope(|s| {
        let sender = std::thread::Builder::new()
            .name("bench-tx".into())
            .spawn_scoped(s, move || {
                let mut tx = tx;
                let r = plan
                    .sender_cpu
                    .map_or(Ok(()), pin)
                    .and_then(|()| send_paced(&mut tx, plan.total, plan.period_ns));
                // Decided before the channel closes: the receiver may stop at once then.
                let cause = r.is_err() && !link.stop.load(Ordering::Relaxed);
                link.sender
                    .store(if cause { FAILED } else { DONE }, Ordering::Release);
                // Closes the channel, so that the receiver sees the end.
                drop(tx);
                if cause {
                    r
                } else {
                    Ok(())
                }
            })
            .map_err(io("spawn the sender thread"))?;
        let receiver = std::thread::Builder::new()
            .name("bench-rx".into())
            .spawn_scoped(s, move || {
                let mut rx = rx;
                let r = plan
                    .receiver_cpu
                    .map_or(Ok(()), pin)
                    .and_then(|()| collect(plan, &mut rx, &mut &link.sender));
                link.stop.store(true, Ordering::Relaxed);
                drop(rx);
                r
            })
            .map_err(|e| {
                link.stop.store(true, Ordering::Relaxed);
                io("spawn the receiver thread")(e)
            })?;
        let received = join(receiver);
        join(sender)?;
        received
    })
}

/// The thread's result; a panic is an error.
fn join<T>(h: std::thread::ScopedJoinHandle<'_, Result<T, IpcError>>) -> Result<T, IpcError> {
    h.join().unwrap_or(Err(IpcError::Panic))
}

// ---------------------------------------------------------------------------------------------
// crossbeam channel.

/// Waits until the channel is empty (the previous message taken, so that a late wake-up never
/// queues the next one), stamps, sends a `CommandSample`.
struct ChannelTx<'a> {
    tx: crossbeam_channel::Sender<CommandSample>,
    stop: &'a AtomicBool,
}

impl Tx for ChannelTx<'_> {
    #[inline]
    fn send(&mut self, seq: u64, stamp: impl FnOnce() -> u64) -> Result<u64, IpcError> {
        spin_for(self.stop, FIRST_TIMEOUT_NS, || {
            self.tx.is_empty().then_some(())
        })
        .ok_or_else(|| IpcError::Timeout("waiting for the receiver to take a message".into()))?;
        let t = stamp();
        let msg = CommandSample {
            seq,
            publish_ns: t,
            ..CommandSample::default()
        };
        self.tx
            .send_timeout(msg, Duration::from_secs(1))
            .map_err(|e| IpcError::Peer(format!("the receiver thread: {e}")))?;
        Ok(t)
    }
}

/// Blocks in `recv_timeout` for up to one slice.
struct ChannelRx(crossbeam_channel::Receiver<CommandSample>);

impl Rx for ChannelRx {
    fn step(&mut self, c: &mut Collector) -> Result<(), IpcError> {
        match self.0.recv_timeout(SLICE) {
            Ok(m) => {
                let t = now_ns();
                c.push(m.seq, m.publish_ns, t);
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => c.eof = true,
        }
        Ok(())
    }
}

/// `crossbeam channel (threads)`.
pub(super) fn crossbeam(plan: &Plan) -> Result<Collected, IpcError> {
    let (tx, rx) = crossbeam_channel::bounded::<CommandSample>(1);
    let link = Link::new();
    let tx = ChannelTx {
        tx,
        stop: &link.stop,
    };
    on_threads(plan, &link, tx, ChannelRx(rx))
}

// ---------------------------------------------------------------------------------------------
// The atomic floor.

/// Waits for the hand-back (the slot is 0), stamps, stores the stamp (at least 1).
struct SlotTx<'a> {
    slot: &'a AtomicU64,
    stop: &'a AtomicBool,
}

impl Tx for SlotTx<'_> {
    #[inline]
    fn send(&mut self, _seq: u64, stamp: impl FnOnce() -> u64) -> Result<u64, IpcError> {
        spin_for(self.stop, FIRST_TIMEOUT_NS, || {
            (self.slot.load(Ordering::Acquire) == 0).then_some(())
        })
        .ok_or_else(|| IpcError::Timeout("waiting for the hand-back".into()))?;
        let t = stamp();
        self.slot.store(t.max(1), Ordering::Release);
        Ok(t)
    }
}

/// Spins for up to one slice until the slot holds a stamp, stamps, hands back (stores 0).
/// The slot carries no sequence number: the receiver counts the stamps.
struct SlotRx<'a> {
    slot: &'a AtomicU64,
    /// Never set: the receiver's wait ends with its slice.
    never: AtomicBool,
    seq: u64,
}

impl Rx for SlotRx<'_> {
    fn step(&mut self, c: &mut Collector) -> Result<(), IpcError> {
        let timeout_ns = SLICE.as_nanos() as u64;
        let Some(stamp) = spin_for(&self.never, timeout_ns, || {
            let v = self.slot.load(Ordering::Acquire);
            (v != 0).then_some(v)
        }) else {
            return Ok(());
        };
        let t = now_ns();
        self.slot.store(0, Ordering::Release);
        c.push(self.seq, stamp, t);
        self.seq += 1;
        Ok(())
    }
}

/// `atomic (threads, floor)`.
pub(super) fn atomic(plan: &Plan) -> Result<Collected, IpcError> {
    // 0: empty (the receiver took the last stamp); otherwise the sender's stamp.
    let slot = AtomicU64::new(0);
    let link = Link::new();
    let tx = SlotTx {
        slot: &slot,
        stop: &link.stop,
    };
    let rx = SlotRx {
        slot: &slot,
        never: AtomicBool::new(false),
        seq: 0,
    };
    on_threads(plan, &link, tx, rx)
}
