//! `gecko bench ipc`: one-way latency of gecko's transport (iceoryx2) next to the usual
//! alternatives, on one machine, with the same payload, the same N and the same pacing.
//!
//! # What one sample is
//! ONE-WAY latency: the sender reads CLOCK_MONOTONIC ([`gecko_runtime::now_ns`]) right before its
//! send call and writes that stamp into the payload; the receiver reads CLOCK_MONOTONIC right
//! after its receive call handed it the message and records the difference. Both ends are on
//! the same machine, so they read the same clock. What the sender does to prepare a message
//! (the iceoryx2 loan, filling a socket buffer or a loaned slice) happens before the stamp;
//! the measured window is: write the stamp, send, transport, wake-up or poll, receive.
//!
//! # Transports (command-sized payload, `size_of::<CommandSample>()` = 168 bytes)
//! 1. `iceoryx2 (polling)`: two processes; the subscriber busy-polls `receive()`.
//! 2. `iceoryx2 (event, WaitSet)`: two processes; after each send the publisher also notifies
//!    an iceoryx2 event; the subscriber sleeps in a WaitSet attached to the listener.
//! 3. `UDP loopback`: two processes, 127.0.0.1 UDP sockets, blocking `recv` (the receiver asks
//!    for a 4 MiB SO_RCVBUF, capped by net.core.rmem_max, so that it queues rather than drops).
//! 4. `Unix datagram`: two processes, `UnixDatagram` sockets in a temporary directory.
//! 5. `crossbeam channel (threads)`: two threads of this process, `bounded(1)`, blocking `recv`
//!    (with a 20 ms timeout); the sender also waits until the channel is empty (its previous
//!    message taken) before it stamps the next, so a late wake-up never queues a message.
//! 6. `atomic (threads, floor)`: two threads and one shared `AtomicU64`: the sender stores its
//!    stamp, the receiver spins until it sees it, stamps, records the difference (one-way by
//!    stamping, not half a round trip) and stores 0 as the hand-back; the sender waits for that
//!    0 before its next sample. This is the cache line crossing cores plus one clock read, the
//!    floor under every transport. Its payload is the 8-byte stamp.
//!
//! The iceoryx2 transports send a real [`CommandSample`] (stamp in `publish_ns`, sequence
//! number in `seq`); the sockets send 168 bytes with the stamp in bytes 0..8 and the sequence
//! number in bytes 8..16 (little endian); the channel sends a `CommandSample` by value.
//!
//! # Size sweep ([`IpcOptions::sizes`])
//! For each size: `iceoryx2 (polling) <size> B`, a `[u8]` slice service (zero-copy), against a
//! socket that copies: `UDP loopback <size> B` up to 65,000 bytes, `Unix stream <size> B`
//! (each message an 8-byte little-endian length, then the payload) above. Per sample the
//! sender writes the whole payload (every byte set to the sequence number's low byte, into
//! the loaned shared memory or into the socket's send buffer), then the 16-byte header (stamp,
//! sequence number) after stamping. The iceoryx2 receiver reads the header only (it holds the
//! whole payload in place, that is the point); a socket receiver has had every byte copied into
//! its buffer when it stamps (for the stream: when the whole message has been read).
//!
//! # Pacing, warm-up, end
//! The sender sends one message every 50 us + 0.5 ns per payload byte (spin-waiting in
//! between, so a receiver that keeps up never queues; on a VM a blocking receiver's wake-up
//! alone takes 25-40 us, and a shorter period makes the next message queue behind a late
//! wake-up): n + warm-up messages numbered from 0, warm-up = 1 % of n (at least 2), which the
//! receiver drops. The receiver ends with the last message, or when the sender has ended and
//! nothing more arrives; every wait has a timeout, and a peer that fails or dies is an error,
//! not a hang. A lost message (UDP, an iceoryx2 safe-overflow overwrite behind a preempted
//! receiver) is missing from the sample, so a [`Sample`] may hold slightly fewer than n
//! latencies.
//!
//! # Partial measurements
//! A loaded machine can slow a transport down so far that its receiver runs out of time: past
//! its deadline (the expected duration four times over, plus 12 s of slack), or 1 s without a
//! message while the sender still runs. That transport keeps what it measured: its
//! [`Sample::partial`] says why it stopped, a warning is logged, and [`report`] names its row
//! `<name> (partial)` and adds a warning note under the table. A transport that measured
//! nothing, or whose peer failed, is still an error.
//!
//! # Processes
//! The calling process receives (on a thread of its own, pinned to the receiver CPU); the
//! sender is a child `self_exe bench-peer ipc <args>`, served by [`peer`]. Every run uses its
//! own iceoryx2 service names (pid, a counter and the clock) and its own temporary directory;
//! nodes, ports and sockets are dropped, and the directory removed, when a transport is done.
//!
//! # Code
//! Every transport implements two small traits, `Tx` (prepare, stamp, send one message) and
//! `Rx` (hand what arrives within one slice to the collector), and the same two loops drive
//! them all: `send_paced` on the sending side, `collect` on the receiving side (`link.rs`).
//! `peer.rs` holds the sender's arguments, the peer process and its end; `iceoryx.rs`,
//! `sockets.rs` and `threads.rs` hold the transports.

mod iceoryx;
mod link;
mod peer;
mod sockets;
mod threads;

#[cfg(test)]
mod tests;

use std::path::Path;

use gecko_msgs::CommandSample;

use link::{on_thread, Collected, Plan};
use peer::Launcher;
pub use peer::{peer, SenderArgs};

/// The command-sized payload \[bytes\].
const COMMAND_BYTES: usize = std::mem::size_of::<CommandSample>();
/// The header of a byte payload: stamp (0..8) and sequence number (8..16), little endian.
const HEADER_BYTES: usize = 16;
/// The largest payload of the size sweep \[bytes\].
const MAX_SIZE: usize = 64 << 20;
/// The largest payload sent over UDP; above it the sweep uses a Unix stream.
const UDP_MAX: usize = 65_000;

const ICE_POLL: &str = "iceoryx2 (polling)";
const ICE_EVENT: &str = "iceoryx2 (event, WaitSet)";
const UDP: &str = "UDP loopback";
const UNIX_DGRAM: &str = "Unix datagram";
const UNIX_STREAM: &str = "Unix stream";
const CROSSBEAM: &str = "crossbeam channel (threads)";
const ATOMIC: &str = "atomic (threads, floor)";

/// What [`report`] appends to the name of a partial row.
pub const PARTIAL_SUFFIX: &str = " (partial)";

/// One measured transport or size.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Sample {
    /// The transport, e.g. `iceoryx2 (polling)`, or transport and size for the sweep, e.g.
    /// `iceoryx2 (polling) 65536 B`.
    pub name: String,
    /// The payload of each message \[bytes\].
    pub payload_bytes: usize,
    /// One-way latencies \[ns\], in arrival order, warm-up dropped.
    pub latencies_ns: Vec<u64>,
    /// Why the measurement stopped before its last message (it timed out), or None if it ran
    /// to the end. A partial sample holds the latencies measured until then.
    pub partial: Option<String>,
}

/// Options.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcOptions {
    /// Messages per transport and size (after the warm-up).
    pub n: usize,
    /// Payload sizes of the sweep \[bytes\], each at least 16 (the header) and at most 64 MiB.
    pub sizes: Vec<usize>,
    /// Pin (sender CPU, receiver CPU), or leave both to the scheduler.
    pub pin: Option<(usize, usize)>,
}

impl Default for IpcOptions {
    fn default() -> Self {
        IpcOptions {
            n: 20_000,
            sizes: vec![64, 1024, 16384, 65536, 262_144, 1_048_576],
            pin: None,
        }
    }
}

/// Why the IPC benchmark failed.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The options cannot be measured.
    #[error("invalid ipc benchmark options: {0}")]
    Options(String),
    /// A transport failed; the transport's name and the reason.
    #[error("{name}: {source}")]
    In {
        /// The transport (the [`Sample::name`] it was measuring).
        name: String,
        /// What went wrong.
        #[source]
        source: Box<IpcError>,
    },
    /// iceoryx2 refused.
    #[error("iceoryx2: cannot {what}: {reason}")]
    Iceoryx {
        /// What was being done.
        what: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// gecko's node helper refused.
    #[error(transparent)]
    Topic(#[from] gecko_runtime::PortError),
    /// A socket, file or thread operation failed.
    #[error("cannot {what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// The kernel refused the CPU pinning.
    #[error("cannot pin to CPU {cpu}: {source}")]
    Pin {
        /// The CPU.
        cpu: usize,
        /// The kernel's reason.
        #[source]
        source: nix::Error,
    },
    /// The peer process could not be started.
    #[error("cannot start the peer `{exe} bench-peer ipc`: {source}")]
    Spawn {
        /// The executable.
        exe: String,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// The peer failed or died.
    #[error("the peer failed: {0}")]
    Peer(String),
    /// A wait ran out.
    #[error("timed out {0}")]
    Timeout(String),
    /// A message did not have the expected form.
    #[error("bad message: {0}")]
    Protocol(String),
    /// Nothing was measured.
    #[error("no samples ({received} messages received, all of them warm-up)")]
    NoSamples {
        /// Messages received, warm-up included.
        received: u64,
    },
    /// A benchmark thread panicked.
    #[error("a benchmark thread panicked")]
    Panic,
}

/// Runs every transport once with a command-sized payload (`size_of::<CommandSample>()`), then
/// the size sweep; returns one [`Sample`] per (transport, size), in that order. `self_exe` is
/// spawned as `self_exe bench-peer ipc <args>` for the sending process; it must parse those
/// args as [`SenderArgs`] and call [`peer`] with them (`gecko bench-peer` does).
pub fn run(opts: &IpcOptions, self_exe: &Path) -> Result<Vec<Sample>, IpcError> {
    run_with(opts, &Launcher::Exe(self_exe))
}

/// The `ipc` report: one row per [`Sample`], in order, with the payload size as an extra
/// column and the p50 ratio to `iceoryx2 (polling)`. A partial sample's row is named
/// `<name> (partial)` ([`PARTIAL_SUFFIX`]) and gets a warning note under the table.
pub fn report(opts: &IpcOptions, samples: Vec<Sample>) -> crate::Report {
    let mut r = crate::Report::new("ipc");
    r.settings.push(("n".into(), opts.n.to_string()));
    r.settings
        .push(("pinned".into(), opts.pin.is_some().to_string()));
    let mut partial = Vec::new();
    for s in samples {
        if let Some(why) = s.partial {
            partial.push((r.rows.len(), why));
        }
        let mut row = crate::row(s.name, s.latencies_ns);
        row.extra
            .push(("payload [B]".into(), s.payload_bytes as f64));
        r.rows.push(row);
    }
    // The ratios first: the reference row keeps its name until then.
    r.ratios_to(ICE_POLL);
    for (i, why) in partial {
        if let Some(row) = r.rows.get_mut(i) {
            r.notes.push(format!(
                "warning: {} is partial ({why}): its percentiles are over the {} latencies \
                 measured until then, not {}",
                row.name, row.n, opts.n
            ));
            row.name.push_str(PARTIAL_SUFFIX);
        }
    }
    r
}

/// [`run`] with the peer started by `launcher`.
fn run_with(opts: &IpcOptions, launcher: &Launcher<'_>) -> Result<Vec<Sample>, IpcError> {
    if opts.n == 0 {
        return Err(IpcError::Options("n must be at least 1".into()));
    }
    if let Some(&s) = opts
        .sizes
        .iter()
        .find(|&&s| !(HEADER_BYTES..=MAX_SIZE).contains(&s))
    {
        return Err(IpcError::Options(format!(
            "payload size {s} B is outside {HEADER_BYTES} B .. {MAX_SIZE} B"
        )));
    }
    gecko_runtime::quiet_iceoryx2();
    let cmd = Plan::new(opts, COMMAND_BYTES);
    let rx_cpu = cmd.receiver_cpu;
    let mut out = vec![
        measure(ICE_POLL, COMMAND_BYTES, || {
            on_thread(rx_cpu, || iceoryx::poll(&cmd, launcher))
        })?,
        measure(ICE_EVENT, COMMAND_BYTES, || {
            on_thread(rx_cpu, || iceoryx::event(&cmd, launcher))
        })?,
        measure(UDP, COMMAND_BYTES, || {
            on_thread(rx_cpu, || sockets::udp(&cmd, launcher))
        })?,
        measure(UNIX_DGRAM, COMMAND_BYTES, || {
            on_thread(rx_cpu, || sockets::unix_dgram(&cmd, launcher))
        })?,
        measure(CROSSBEAM, COMMAND_BYTES, || threads::crossbeam(&cmd))?,
        measure(ATOMIC, 8, || threads::atomic(&cmd))?,
    ];
    for &size in &opts.sizes {
        let plan = Plan::new(opts, size);
        out.push(measure(&format!("{ICE_POLL} {size} B"), size, || {
            on_thread(rx_cpu, || iceoryx::slice(&plan, launcher))
        })?);
        if size <= UDP_MAX {
            out.push(measure(&format!("{UDP} {size} B"), size, || {
                on_thread(rx_cpu, || sockets::udp(&plan, launcher))
            })?);
        } else {
            out.push(measure(&format!("{UNIX_STREAM} {size} B"), size, || {
                on_thread(rx_cpu, || sockets::unix_stream(&plan, launcher))
            })?);
        }
    }
    Ok(out)
}

/// Measures one transport (or size) with `f`; its error is wrapped with `name`.
fn measure(
    name: &str,
    payload_bytes: usize,
    f: impl FnOnce() -> Result<Collected, IpcError>,
) -> Result<Sample, IpcError> {
    tracing::debug!("ipc bench: measuring {name}");
    match f() {
        Ok(c) => {
            if let Some(why) = &c.partial {
                tracing::warn!(
                    "ipc bench: {name} {why}; reporting the {} latencies measured until then",
                    c.latencies.len()
                );
            }
            Ok(Sample {
                name: name.to_string(),
                payload_bytes,
                latencies_ns: c.latencies,
                partial: c.partial,
            })
        }
        Err(e) => Err(IpcError::In {
            name: name.to_string(),
            source: Box::new(e),
        }),
    }
}
