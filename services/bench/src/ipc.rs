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
//! wake-up): n + warm-up messages numbered from 0,
//! warm-up = 1 % of n (at least 2), which the receiver drops. The receiver ends with the last
//! message, when the sender has ended and nothing more arrives, or after 1 s without a message;
//! every wait has a timeout, and a peer that fails or dies is an error, not a hang. A lost
//! message (UDP, an iceoryx2 safe-overflow overwrite behind a preempted receiver) is missing
//! from the sample, so a [`Sample`] may hold slightly fewer than n latencies.
//!
//! # Processes
//! The calling process receives (on a thread of its own, pinned to the receiver CPU); the
//! sender is a child `self_exe bench-peer <args>`, served by [`peer`]. Every run uses its own
//! iceoryx2 service names (pid, a counter and the clock) and its own temporary directory;
//! nodes, ports and sockets are dropped, and the directory removed, when a transport is done.

use std::io::{ErrorKind, Read, Write};
use std::net::UdpSocket;
use std::os::unix::net::{UnixDatagram, UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use gecko_msgs::CommandSample;
use gecko_runtime::now_ns;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

/// The command-sized payload [bytes].
const COMMAND_BYTES: usize = std::mem::size_of::<CommandSample>();
/// The header of a byte payload: stamp (0..8) and sequence number (8..16), little endian.
const HEADER_BYTES: usize = 16;
/// The largest payload of the size sweep [bytes].
const MAX_SIZE: usize = 64 << 20;
/// The largest payload sent over UDP; above it the sweep uses a Unix stream.
const UDP_MAX: usize = 65_000;
/// The UDP receiver's SO_RCVBUF request [bytes].
const UDP_RCVBUF: usize = 4 << 20;
/// Pacing: the base period between two sends [ns] ...
const BASE_PERIOD_NS: u64 = 50_000;
/// ... plus this many picoseconds per payload byte (0.5 ns/B: 1 MiB every ~0.57 ms).
const PERIOD_PS_PER_BYTE: u64 = 500;
/// How long one receive step waits before the receiver looks at its peer and its clocks.
const SLICE: Duration = Duration::from_millis(20);
/// The longest wait for the first message (process start, iceoryx2 node creation) [ns].
const FIRST_TIMEOUT_NS: u64 = 10_000_000_000;
/// The receiver ends after this long without a message [ns].
const IDLE_TIMEOUT_NS: u64 = 1_000_000_000;
/// The longest wait for a peer to exit once the receiver is done.
const EXIT_TIMEOUT: Duration = Duration::from_secs(5);
/// The iceoryx2 sender waits this long for its subscriber to appear, and to leave [ns].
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

const ICE_POLL: &str = "iceoryx2 (polling)";
const ICE_EVENT: &str = "iceoryx2 (event, WaitSet)";
const UDP: &str = "UDP loopback";
const UNIX_DGRAM: &str = "Unix datagram";
const UNIX_STREAM: &str = "Unix stream";
const CROSSBEAM: &str = "crossbeam channel (threads)";
const ATOMIC: &str = "atomic (threads, floor)";

/// One measured transport or size.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Sample {
    /// The transport, e.g. `iceoryx2 (polling)`, or transport and size for the sweep, e.g.
    /// `iceoryx2 (polling) 65536 B`.
    pub name: String,
    /// The payload of each message [bytes].
    pub payload_bytes: usize,
    /// One-way latencies [ns], in arrival order, warm-up dropped.
    pub latencies_ns: Vec<u64>,
}

/// Options.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcOptions {
    /// Messages per transport and size (after the warm-up).
    pub n: usize,
    /// Payload sizes of the sweep [bytes], each at least 16 (the header) and at most 64 MiB.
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
    /// `bench-peer` got arguments it does not understand.
    #[error("bad bench-peer arguments: {0}")]
    PeerArgs(String),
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
    #[error("cannot start the peer `{exe} bench-peer`: {source}")]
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
/// spawned as `self_exe bench-peer <args>` for the sending process; it must call [`peer`] with
/// those args.
pub fn run(opts: &IpcOptions, self_exe: &Path) -> Result<Vec<Sample>, IpcError> {
    run_with(opts, &Launcher::Exe(self_exe))
}

/// The child side, called by the hidden CLI subcommand `gecko bench-peer <args...>`; `args` are
/// exactly the strings [`run`] passed after `bench-peer`. Sends the messages, then returns.
pub fn peer(args: &[String]) -> Result<(), IpcError> {
    let a = PeerArgs::parse(args)?;
    gecko_runtime::quiet_iceoryx2();
    if let Some(cpu) = a.cpu {
        pin(cpu)?;
    }
    match a.kind {
        Kind::IcePoll => send_ice_command(&a, false),
        Kind::IceEvent => send_ice_command(&a, true),
        Kind::IceSlice => send_ice_slice(&a),
        Kind::Udp => send_udp(&a),
        Kind::UnixDgram => send_unix_dgram(&a),
        Kind::UnixStream => send_unix_stream(&a),
    }
}

// ---------------------------------------------------------------------------------------------
// The plan of one measurement, and the peer's arguments.

/// How one transport and size is measured.
#[derive(Debug, Clone, Copy)]
struct Plan {
    n: usize,
    warmup: u64,
    total: u64,
    period_ns: u64,
    size: usize,
    sender_cpu: Option<usize>,
    receiver_cpu: Option<usize>,
}

impl Plan {
    fn new(opts: &IpcOptions, size: usize) -> Plan {
        let warmup = (opts.n as u64 / 100).max(2);
        Plan {
            n: opts.n,
            warmup,
            total: opts.n as u64 + warmup,
            period_ns: BASE_PERIOD_NS + (size as u64).saturating_mul(PERIOD_PS_PER_BYTE) / 1000,
            size,
            sender_cpu: opts.pin.map(|p| p.0),
            receiver_cpu: opts.pin.map(|p| p.1),
        }
    }

    /// The receiver gives up at this time (the expected duration four times over, plus slack).
    fn deadline(&self, start_ns: u64) -> u64 {
        let expected = self.total.saturating_mul(self.period_ns).saturating_mul(4);
        start_ns
            .saturating_add(FIRST_TIMEOUT_NS)
            .saturating_add(expected)
            .saturating_add(2 * IDLE_TIMEOUT_NS)
    }

    fn peer_args(&self, kind: Kind, target: &str) -> Vec<String> {
        PeerArgs {
            kind,
            size: self.size,
            total: self.total,
            period_ns: self.period_ns,
            cpu: self.sender_cpu,
            target: target.to_string(),
        }
        .to_args()
    }
}

/// What the peer sends over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    IcePoll,
    IceEvent,
    IceSlice,
    Udp,
    UnixDgram,
    UnixStream,
}

impl Kind {
    const ALL: [Kind; 6] = [
        Kind::IcePoll,
        Kind::IceEvent,
        Kind::IceSlice,
        Kind::Udp,
        Kind::UnixDgram,
        Kind::UnixStream,
    ];

    fn tag(self) -> &'static str {
        match self {
            Kind::IcePoll => "iceoryx2-poll",
            Kind::IceEvent => "iceoryx2-event",
            Kind::IceSlice => "iceoryx2-slice",
            Kind::Udp => "udp",
            Kind::UnixDgram => "unix-dgram",
            Kind::UnixStream => "unix-stream",
        }
    }
}

/// The peer's arguments, passed as `key=value` strings.
#[derive(Debug, Clone, PartialEq, Eq)]
struct PeerArgs {
    kind: Kind,
    size: usize,
    total: u64,
    period_ns: u64,
    cpu: Option<usize>,
    /// The iceoryx2 service prefix, the UDP address or the socket path.
    target: String,
}

impl PeerArgs {
    fn to_args(&self) -> Vec<String> {
        vec![
            format!("kind={}", self.kind.tag()),
            format!("size={}", self.size),
            format!("total={}", self.total),
            format!("period-ns={}", self.period_ns),
            match self.cpu {
                Some(c) => format!("cpu={c}"),
                None => "cpu=none".to_string(),
            },
            format!("target={}", self.target),
        ]
    }

    fn parse(args: &[String]) -> Result<PeerArgs, IpcError> {
        let bad = |m: String| IpcError::PeerArgs(m);
        let (mut kind, mut size, mut total, mut period_ns, mut cpu, mut target) =
            (None, None, None, None, None, None);
        for arg in args {
            let (key, value) = arg
                .split_once('=')
                .ok_or_else(|| bad(format!("`{arg}` is not key=value")))?;
            let number = |v: &str| {
                v.parse::<u64>()
                    .map_err(|_| bad(format!("`{arg}`: not a number")))
            };
            match key {
                "kind" => {
                    kind = Some(
                        Kind::ALL
                            .into_iter()
                            .find(|k| k.tag() == value)
                            .ok_or_else(|| bad(format!("unknown kind `{value}`")))?,
                    )
                }
                "size" => size = Some(number(value)? as usize),
                "total" => total = Some(number(value)?),
                "period-ns" => period_ns = Some(number(value)?),
                "cpu" => {
                    cpu = Some(if value == "none" {
                        None
                    } else {
                        Some(number(value)? as usize)
                    })
                }
                "target" => target = Some(value.to_string()),
                _ => return Err(bad(format!("unknown key `{key}`"))),
            }
        }
        let missing = |k: &str| bad(format!("missing {k}="));
        let a = PeerArgs {
            kind: kind.ok_or_else(|| missing("kind"))?,
            size: size.ok_or_else(|| missing("size"))?,
            total: total.ok_or_else(|| missing("total"))?,
            period_ns: period_ns.ok_or_else(|| missing("period-ns"))?,
            cpu: cpu.ok_or_else(|| missing("cpu"))?,
            target: target.ok_or_else(|| missing("target"))?,
        };
        if a.size < HEADER_BYTES || a.size > MAX_SIZE + 8 {
            return Err(bad(format!("size {} out of range", a.size)));
        }
        Ok(a)
    }
}

// ---------------------------------------------------------------------------------------------
// The runner.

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
    let mut out = Vec::new();
    out.push(measure(ICE_POLL, COMMAND_BYTES, || {
        on_thread(rx_cpu, || recv_ice_command(&cmd, launcher, false))
    })?);
    out.push(measure(ICE_EVENT, COMMAND_BYTES, || {
        on_thread(rx_cpu, || recv_ice_command(&cmd, launcher, true))
    })?);
    out.push(measure(UDP, COMMAND_BYTES, || {
        on_thread(rx_cpu, || recv_udp(&cmd, launcher))
    })?);
    out.push(measure(UNIX_DGRAM, COMMAND_BYTES, || {
        on_thread(rx_cpu, || recv_unix_dgram(&cmd, launcher))
    })?);
    out.push(measure(CROSSBEAM, COMMAND_BYTES, || {
        threads_crossbeam(&cmd)
    })?);
    out.push(measure(ATOMIC, 8, || threads_atomic(&cmd))?);
    for &size in &opts.sizes {
        let plan = Plan::new(opts, size);
        out.push(measure(&format!("{ICE_POLL} {size} B"), size, || {
            on_thread(rx_cpu, || recv_ice_slice(&plan, launcher))
        })?);
        if size <= UDP_MAX {
            out.push(measure(&format!("{UDP} {size} B"), size, || {
                on_thread(rx_cpu, || recv_udp(&plan, launcher))
            })?);
        } else {
            out.push(measure(&format!("{UNIX_STREAM} {size} B"), size, || {
                on_thread(rx_cpu, || recv_unix_stream(&plan, launcher))
            })?);
        }
    }
    Ok(out)
}

fn measure(
    name: &str,
    payload_bytes: usize,
    f: impl FnOnce() -> Result<Vec<u64>, IpcError>,
) -> Result<Sample, IpcError> {
    tracing::debug!("ipc bench: measuring {name}");
    match f() {
        Ok(latencies_ns) => Ok(Sample {
            name: name.to_string(),
            payload_bytes,
            latencies_ns,
        }),
        Err(e) => Err(IpcError::In {
            name: name.to_string(),
            source: Box::new(e),
        }),
    }
}

/// Runs `f` on a thread of its own, pinned to `cpu` (so the caller's affinity stays as it is).
fn on_thread<T: Send>(
    cpu: Option<usize>,
    f: impl FnOnce() -> Result<T, IpcError> + Send,
) -> Result<T, IpcError> {
    std::thread::scope(|s| {
        let h = std::thread::Builder::new()
            .name("bench-rx".into())
            .spawn_scoped(s, move || {
                if let Some(cpu) = cpu {
                    pin(cpu)?;
                }
                f()
            })
            .map_err(io("spawn the receiver thread"))?;
        h.join().unwrap_or(Err(IpcError::Panic))
    })
}

/// Pins the calling thread to `cpu`.
fn pin(cpu: usize) -> Result<(), IpcError> {
    let mut set = nix::sched::CpuSet::new();
    set.set(cpu)
        .and_then(|()| nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set))
        .map_err(|source| IpcError::Pin { cpu, source })
}

fn io(what: &str) -> impl FnOnce(std::io::Error) -> IpcError + '_ {
    move |source| IpcError::Io {
        what: what.to_string(),
        source,
    }
}

fn ice<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> IpcError + '_ {
    move |e| IpcError::Iceoryx {
        what: what.to_string(),
        reason: format!("{e:?}"),
    }
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(ice("use the service name"))
}

/// A name no other run (in this or another process) uses.
fn unique_tag() -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    format!(
        "gecko-bench-{}-{}-{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed),
        now_ns() % 1_000_000_000
    )
}

/// Spins until CLOCK_MONOTONIC reaches `t_ns`; returns the time read last (>= `t_ns`).
#[inline]
fn spin_until(t_ns: u64) -> u64 {
    loop {
        let now = now_ns();
        if now >= t_ns {
            return now;
        }
        std::hint::spin_loop();
    }
}

fn is_timeout(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
    )
}

fn write_header(buf: &mut [u8], stamp_ns: u64, seq: u64) {
    if let Some(h) = buf.get_mut(0..8) {
        h.copy_from_slice(&stamp_ns.to_le_bytes());
    }
    if let Some(h) = buf.get_mut(8..16) {
        h.copy_from_slice(&seq.to_le_bytes());
    }
}

fn read_u64(buf: &[u8], at: usize) -> Option<u64> {
    let bytes: [u8; 8] = buf.get(at..at + 8)?.try_into().ok()?;
    Some(u64::from_le_bytes(bytes))
}

/// (stamp, seq) of a byte payload of exactly `size` bytes.
fn read_header(buf: &[u8], size: usize) -> Result<(u64, u64), IpcError> {
    if buf.len() != size {
        return Err(IpcError::Protocol(format!(
            "{} B where {size} B were expected",
            buf.len()
        )));
    }
    match (read_u64(buf, 0), read_u64(buf, 8)) {
        (Some(stamp), Some(seq)) => Ok((stamp, seq)),
        _ => Err(IpcError::Protocol(format!("{} B message", buf.len()))),
    }
}

/// A temporary directory for socket files, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Result<TempDir, IpcError> {
        let path = std::env::temp_dir().join(unique_tag());
        std::fs::create_dir(&path).map_err(|source| IpcError::Io {
            what: format!("create {}", path.display()),
            source,
        })?;
        Ok(TempDir(path))
    }

    /// `name` in the directory, as the string the peer gets.
    fn file(&self, name: &str) -> Result<(PathBuf, String), IpcError> {
        let path = self.0.join(name);
        let text = path
            .to_str()
            .ok_or_else(|| IpcError::Options(format!("temp path {} is not UTF-8", path.display())))?
            .to_string();
        Ok((path, text))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

// ---------------------------------------------------------------------------------------------
// The peer: a child process (or, in the tests, a thread).

enum Launcher<'a> {
    /// `exe bench-peer <args>`.
    Exe(&'a Path),
    /// [`peer`] on a thread of this process.
    #[cfg(test)]
    Thread,
}

impl Launcher<'_> {
    fn spawn(&self, args: Vec<String>) -> Result<Peer, IpcError> {
        match self {
            Launcher::Exe(exe) => {
                let spawn_err = |source| IpcError::Spawn {
                    exe: exe.display().to_string(),
                    source,
                };
                let mut child = Command::new(exe)
                    .arg("bench-peer")
                    .args(&args)
                    .stdin(Stdio::null())
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .map_err(spawn_err)?;
                // Read the peer's stderr as it comes (a full pipe would block it), for the error.
                let stderr = match child.stderr.take() {
                    Some(mut pipe) => std::thread::Builder::new()
                        .name("bench-peer-stderr".into())
                        .spawn(move || {
                            let mut text = Vec::new();
                            let _ = pipe.read_to_end(&mut text);
                            text
                        })
                        .ok(),
                    None => None,
                };
                Ok(Peer {
                    inner: PeerInner::Process { child, stderr },
                    exit: None,
                })
            }
            #[cfg(test)]
            Launcher::Thread => {
                let h = std::thread::Builder::new()
                    .name("bench-peer".into())
                    .spawn(move || peer(&args))
                    .map_err(io("spawn the peer thread"))?;
                Ok(Peer {
                    inner: PeerInner::Thread(Some(h)),
                    exit: None,
                })
            }
        }
    }
}

struct Peer {
    inner: PeerInner,
    /// How it ended, once it has.
    exit: Option<Result<(), String>>,
}

enum PeerInner {
    Process {
        child: Child,
        stderr: Option<JoinHandle<Vec<u8>>>,
    },
    #[cfg(test)]
    Thread(Option<JoinHandle<Result<(), IpcError>>>),
}

impl Peer {
    /// How the peer ended, or None while it runs.
    fn poll(&mut self) -> Option<Result<(), String>> {
        if self.exit.is_none() {
            self.exit = match &mut self.inner {
                PeerInner::Process { child, stderr } => match child.try_wait() {
                    Ok(None) => None,
                    Ok(Some(status)) if status.success() => Some(Ok(())),
                    Ok(Some(status)) => {
                        let text = stderr
                            .take()
                            .and_then(|h| h.join().ok())
                            .map(|t| String::from_utf8_lossy(&t).trim().to_string())
                            .unwrap_or_default();
                        let tail: String = {
                            let chars: Vec<char> = text.chars().collect();
                            chars[chars.len().saturating_sub(2000)..].iter().collect()
                        };
                        Some(Err(if tail.is_empty() {
                            format!("{status}")
                        } else {
                            format!("{status}: {tail}")
                        }))
                    }
                    Err(e) => Some(Err(format!("cannot wait for it: {e}"))),
                },
                #[cfg(test)]
                PeerInner::Thread(h) => {
                    if h.as_ref().is_some_and(|h| h.is_finished()) {
                        h.take().map(|h| match h.join() {
                            Ok(Ok(())) => Ok(()),
                            Ok(Err(e)) => Err(e.to_string()),
                            Err(_) => Err("the peer thread panicked".into()),
                        })
                    } else {
                        None
                    }
                }
            };
        }
        self.exit.clone()
    }

    /// Waits up to `timeout` for the peer to end (then kills it); Ok if it succeeded.
    fn finish(mut self, timeout: Duration) -> Result<(), IpcError> {
        let end = now_ns().saturating_add(timeout.as_nanos() as u64);
        loop {
            if let Some(r) = self.poll() {
                return r.map_err(IpcError::Peer);
            }
            if now_ns() > end {
                self.kill();
                return Err(IpcError::Timeout("waiting for the peer to exit".into()));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn kill(&mut self) {
        match &mut self.inner {
            PeerInner::Process { child, .. } => {
                let _ = child.kill();
                let _ = child.wait();
            }
            // A thread cannot be killed; it ends by itself (every wait of the sender is bounded).
            #[cfg(test)]
            PeerInner::Thread(_) => {}
        }
        self.exit = Some(Err("killed".into()));
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        if self.exit.is_none() {
            self.kill();
        }
    }
}

/// Ends a process measurement: the receiver's ports are already dropped; the peer must end
/// too. The collection's error comes first (it says more than the peer's exit).
fn conclude(result: Result<Vec<u64>, IpcError>, peer: Peer) -> Result<Vec<u64>, IpcError> {
    let exit = peer.finish(EXIT_TIMEOUT);
    let latencies = result?;
    exit?;
    Ok(latencies)
}

// ---------------------------------------------------------------------------------------------
// The receiver's loop.

struct Collector {
    n: usize,
    warmup: u64,
    total: u64,
    latencies: Vec<u64>,
    received: u64,
    last_rx_ns: u64,
    /// The last message arrived.
    done: bool,
    /// The sender closed the stream or the channel.
    eof: bool,
}

impl Collector {
    fn new(plan: &Plan) -> Collector {
        Collector {
            n: plan.n,
            warmup: plan.warmup,
            total: plan.total,
            latencies: Vec::with_capacity(plan.n),
            received: 0,
            last_rx_ns: 0,
            done: false,
            eof: false,
        }
    }

    #[inline]
    fn push(&mut self, seq: u64, stamp_ns: u64, rx_ns: u64) {
        self.received += 1;
        self.last_rx_ns = rx_ns;
        if seq >= self.warmup && seq < self.total && self.latencies.len() < self.n {
            self.latencies.push(rx_ns.saturating_sub(stamp_ns));
        }
        if seq.saturating_add(1) >= self.total || self.latencies.len() >= self.n {
            self.done = true;
        }
    }
}

/// Calls `step` (which receives what arrives within about one [`SLICE`]) until the last
/// message, the sender's end, a silence of [`IDLE_TIMEOUT_NS`] or a timeout.
fn collect(
    plan: &Plan,
    mut peer: Option<&mut Peer>,
    mut step: impl FnMut(&mut Collector) -> Result<(), IpcError>,
) -> Result<Vec<u64>, IpcError> {
    let start = now_ns();
    let deadline = plan.deadline(start);
    let mut c = Collector::new(plan);
    loop {
        let before = c.received;
        step(&mut c)?;
        if c.done {
            break;
        }
        let now = now_ns();
        if now > deadline {
            return Err(IpcError::Timeout(format!(
                "after {} of {} messages",
                c.received, plan.total
            )));
        }
        if c.received != before {
            continue;
        }
        // Nothing arrived for a whole slice.
        if c.eof {
            break;
        }
        if let Some(p) = peer.as_deref_mut() {
            match p.poll() {
                Some(Err(reason)) => return Err(IpcError::Peer(reason)),
                Some(Ok(())) => break,
                None => {}
            }
        }
        if c.received == 0 {
            if now > start.saturating_add(FIRST_TIMEOUT_NS) {
                return Err(IpcError::Timeout("waiting for the first message".into()));
            }
        } else if now > c.last_rx_ns.saturating_add(IDLE_TIMEOUT_NS) {
            break;
        }
    }
    if c.latencies.is_empty() {
        return Err(IpcError::NoSamples {
            received: c.received,
        });
    }
    Ok(c.latencies)
}

// ---------------------------------------------------------------------------------------------
// iceoryx2.

fn node_name(side: &str) -> String {
    format!("gecko-bench-{}-{side}", std::process::id())
}

fn recv_ice_command(
    plan: &Plan,
    launcher: &Launcher<'_>,
    event: bool,
) -> Result<Vec<u64>, IpcError> {
    let tag = unique_tag();
    let node = gecko_runtime::make_node(&node_name("rx"))?;
    let service = node
        .service_builder(&service_name(&format!("{tag}/data"))?)
        .publish_subscribe::<CommandSample>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(4)
        .create()
        .map_err(ice("create the data service"))?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(SUBSCRIBER_BUFFER)
        .create()
        .map_err(ice("create the subscriber"))?;
    let kind = if event { Kind::IceEvent } else { Kind::IcePoll };

    let drain = |c: &mut Collector| -> Result<(), IpcError> {
        while let Some(s) = subscriber.receive().map_err(ice("receive"))? {
            let t = now_ns();
            let p = s.payload();
            c.push(p.seq, p.publish_ns, t);
        }
        Ok(())
    };

    if !event {
        let mut peer = launcher.spawn(plan.peer_args(kind, &tag))?;
        let result = collect(plan, Some(&mut peer), |c| {
            let end = now_ns().saturating_add(SLICE.as_nanos() as u64);
            let mut empty = 0u32;
            loop {
                match subscriber.receive().map_err(ice("receive"))? {
                    Some(s) => {
                        let t = now_ns();
                        let p = s.payload();
                        c.push(p.seq, p.publish_ns, t);
                        return Ok(());
                    }
                    None => {
                        empty = empty.wrapping_add(1);
                        if empty % 256 == 0 && now_ns() > end {
                            return Ok(());
                        }
                        std::hint::spin_loop();
                    }
                }
            }
        });
        drop(subscriber);
        drop(service);
        drop(node);
        return conclude(result, peer);
    }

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
        .create::<ipc::Service>()
        .map_err(ice("create the WaitSet"))?;
    let guard = waitset
        .attach_notification(&listener)
        .map_err(ice("attach the listener"))?;
    let mut peer = launcher.spawn(plan.peer_args(kind, &tag))?;
    let result = collect(plan, Some(&mut peer), |c| {
        let mut failure = None;
        waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&guard) {
                        // Consume the notifications, or the WaitSet fires again at once.
                        let r = listener
                            .try_wait(|_| {})
                            .map_err(ice("read the listener"))
                            .and_then(|_| drain(c));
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
        drain(c)
    });
    drop(guard);
    drop(waitset);
    drop(listener);
    drop(wake);
    drop(subscriber);
    drop(service);
    drop(node);
    conclude(result, peer)
}

fn recv_ice_slice(plan: &Plan, launcher: &Launcher<'_>) -> Result<Vec<u64>, IpcError> {
    let tag = unique_tag();
    let node = gecko_runtime::make_node(&node_name("rx"))?;
    let service = node
        .service_builder(&service_name(&format!("{tag}/data"))?)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(subscriber_buffer(plan.size))
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(4)
        .create()
        .map_err(ice("create the data service"))?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(subscriber_buffer(plan.size))
        .create()
        .map_err(ice("create the subscriber"))?;
    let size = plan.size;
    let mut peer = launcher.spawn(plan.peer_args(Kind::IceSlice, &tag))?;
    let result = collect(plan, Some(&mut peer), |c| {
        let end = now_ns().saturating_add(SLICE.as_nanos() as u64);
        let mut empty = 0u32;
        loop {
            match subscriber.receive().map_err(ice("receive"))? {
                Some(s) => {
                    let t = now_ns();
                    let (stamp, seq) = read_header(s.payload(), size)?;
                    c.push(seq, stamp, t);
                    return Ok(());
                }
                None => {
                    empty = empty.wrapping_add(1);
                    if empty % 256 == 0 && now_ns() > end {
                        return Ok(());
                    }
                    std::hint::spin_loop();
                }
            }
        }
    });
    drop(subscriber);
    drop(service);
    drop(node);
    conclude(result, peer)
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

fn send_ice_command(a: &PeerArgs, event: bool) -> Result<(), IpcError> {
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
    let subscribers = || service.dynamic_config().number_of_subscribers();
    wait_subscribers(subscribers, true)?;
    publisher
        .update_connections()
        .map_err(ice("connect to the subscriber"))?;
    let mut next = now_ns();
    for seq in 0..a.total {
        let sample = publisher.loan_uninit().map_err(ice("loan"))?;
        let stamp = spin_until(next);
        let sample = sample.write_payload(CommandSample {
            seq,
            publish_ns: stamp,
            ..CommandSample::default()
        });
        sample.send().map_err(ice("send"))?;
        if let Some(n) = &notifier {
            n.notify().map_err(ice("notify"))?;
        }
        next = stamp.saturating_add(a.period_ns);
    }
    // Keep the publisher (and its samples) until the receiver is done with them.
    let r = wait_subscribers(subscribers, false);
    drop(notifier);
    drop(wake);
    drop(publisher);
    drop(service);
    drop(node);
    r
}

fn send_ice_slice(a: &PeerArgs) -> Result<(), IpcError> {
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
    let subscribers = || service.dynamic_config().number_of_subscribers();
    wait_subscribers(subscribers, true)?;
    publisher
        .update_connections()
        .map_err(ice("connect to the subscriber"))?;
    let mut next = now_ns();
    for seq in 0..a.total {
        let fill = seq as u8;
        // The whole payload is written in place (the zero-copy sender still fills its message).
        let mut sample = publisher
            .loan_slice_uninit(a.size)
            .map_err(ice("loan"))?
            .write_from_fn(|_| fill);
        let stamp = spin_until(next);
        write_header(sample.payload_mut(), stamp, seq);
        sample.send().map_err(ice("send"))?;
        next = stamp.saturating_add(a.period_ns);
    }
    let r = wait_subscribers(subscribers, false);
    drop(publisher);
    drop(service);
    drop(node);
    r
}

// ---------------------------------------------------------------------------------------------
// Sockets.

fn recv_udp(plan: &Plan, launcher: &Launcher<'_>) -> Result<Vec<u64>, IpcError> {
    let socket = UdpSocket::bind("127.0.0.1:0").map_err(io("bind a UDP socket"))?;
    socket
        .set_read_timeout(Some(SLICE))
        .map_err(io("set the UDP read timeout"))?;
    // A deep receive queue, so that a preempted receiver queues (and shows it) rather than
    // drops; best effort: the kernel caps it at net.core.rmem_max.
    if let Err(e) =
        nix::sys::socket::setsockopt(&socket, nix::sys::socket::sockopt::RcvBuf, &UDP_RCVBUF)
    {
        tracing::debug!("ipc bench: UDP SO_RCVBUF {UDP_RCVBUF}: {e}");
    }
    let addr = socket.local_addr().map_err(io("read the UDP address"))?;
    let size = plan.size;
    // One byte more than expected, so that a longer datagram is seen as such.
    let mut buf = vec![0u8; size + 1];
    let mut peer = launcher.spawn(plan.peer_args(Kind::Udp, &addr.to_string()))?;
    let result = collect(plan, Some(&mut peer), |c| match socket.recv(&mut buf) {
        Ok(len) => {
            let t = now_ns();
            let (stamp, seq) = read_header(buf.get(..len).unwrap_or_default(), size)?;
            c.push(seq, stamp, t);
            Ok(())
        }
        Err(e) if is_timeout(&e) => Ok(()),
        Err(e) => Err(io("receive UDP")(e)),
    });
    drop(socket);
    conclude(result, peer)
}

fn recv_unix_dgram(plan: &Plan, launcher: &Launcher<'_>) -> Result<Vec<u64>, IpcError> {
    let dir = TempDir::new()?;
    let (path, target) = dir.file("rx.sock")?;
    let socket = UnixDatagram::bind(&path).map_err(io("bind a Unix datagram socket"))?;
    socket
        .set_read_timeout(Some(SLICE))
        .map_err(io("set the Unix datagram read timeout"))?;
    let size = plan.size;
    let mut buf = vec![0u8; size + 1];
    let mut peer = launcher.spawn(plan.peer_args(Kind::UnixDgram, &target))?;
    let result = collect(plan, Some(&mut peer), |c| match socket.recv(&mut buf) {
        Ok(len) => {
            let t = now_ns();
            let (stamp, seq) = read_header(buf.get(..len).unwrap_or_default(), size)?;
            c.push(seq, stamp, t);
            Ok(())
        }
        Err(e) if is_timeout(&e) => Ok(()),
        Err(e) => Err(io("receive a Unix datagram")(e)),
    });
    drop(socket);
    let r = conclude(result, peer);
    drop(dir);
    r
}

fn recv_unix_stream(plan: &Plan, launcher: &Launcher<'_>) -> Result<Vec<u64>, IpcError> {
    let dir = TempDir::new()?;
    let (path, target) = dir.file("stream.sock")?;
    let listener = UnixListener::bind(&path).map_err(io("bind a Unix stream socket"))?;
    listener
        .set_nonblocking(true)
        .map_err(io("make the listener non-blocking"))?;
    let mut peer = launcher.spawn(plan.peer_args(Kind::UnixStream, &target))?;
    let accept_end = now_ns().saturating_add(FIRST_TIMEOUT_NS);
    let stream = loop {
        match listener.accept() {
            Ok((s, _)) => break s,
            Err(e) if is_timeout(&e) => {}
            Err(e) => return conclude(Err(io("accept the peer")(e)), peer),
        }
        if let Some(r) = peer.poll() {
            let e = match r {
                Err(reason) => IpcError::Peer(reason),
                Ok(()) => IpcError::Peer("it ended without connecting".into()),
            };
            return Err(e);
        }
        if now_ns() > accept_end {
            return conclude(
                Err(IpcError::Timeout("waiting for the peer to connect".into())),
                peer,
            );
        }
        std::thread::sleep(Duration::from_micros(200));
    };
    drop(listener);
    let mut stream = stream;
    let setup = stream
        .set_nonblocking(false)
        .and_then(|()| stream.set_read_timeout(Some(SLICE)));
    if let Err(e) = setup {
        return conclude(Err(io("set up the stream")(e)), peer);
    }
    let size = plan.size;
    let frame = 8 + size;
    let mut buf = vec![0u8; frame];
    let mut filled = 0usize;
    let result = collect(plan, Some(&mut peer), |c| {
        // Read until one whole message is in, the slice passes without data, or the end.
        loop {
            let Some(rest) = buf.get_mut(filled..) else {
                return Err(IpcError::Protocol("frame overrun".into()));
            };
            match stream.read(rest) {
                Ok(0) => {
                    c.eof = true;
                    return Ok(());
                }
                Ok(k) => {
                    filled += k;
                    if filled == frame {
                        let t = now_ns();
                        filled = 0;
                        let len = read_u64(&buf, 0).unwrap_or(0);
                        if len != size as u64 {
                            return Err(IpcError::Protocol(format!(
                                "length prefix {len} where {size} was expected"
                            )));
                        }
                        let (stamp, seq) = read_header(buf.get(8..).unwrap_or_default(), size)?;
                        c.push(seq, stamp, t);
                        return Ok(());
                    }
                }
                Err(e) if is_timeout(&e) => return Ok(()),
                Err(e) => return Err(io("read the Unix stream")(e)),
            }
        }
    });
    drop(stream);
    let r = conclude(result, peer);
    drop(dir);
    r
}

/// The sender's loop over a byte buffer: fill `payload` (whole), stamp, header, `send`.
fn send_paced(
    a: &PeerArgs,
    buf: &mut [u8],
    header_at: usize,
    mut send: impl FnMut(&[u8]) -> std::io::Result<()>,
) -> Result<(), IpcError> {
    let mut next = now_ns();
    for seq in 0..a.total {
        let payload = buf.get_mut(header_at..).unwrap_or_default();
        payload.fill(seq as u8);
        let stamp = spin_until(next);
        write_header(payload, stamp, seq);
        send(buf).map_err(io("send"))?;
        next = stamp.saturating_add(a.period_ns);
    }
    Ok(())
}

fn send_udp(a: &PeerArgs) -> Result<(), IpcError> {
    let socket = UdpSocket::bind("127.0.0.1:0").map_err(io("bind a UDP socket"))?;
    socket
        .connect(a.target.as_str())
        .map_err(io("connect the UDP socket"))?;
    let mut buf = vec![0u8; a.size];
    send_paced(a, &mut buf, 0, |b| {
        let k = socket.send(b)?;
        if k == b.len() {
            Ok(())
        } else {
            Err(std::io::Error::other(format!("sent {k} of {} B", b.len())))
        }
    })
}

fn send_unix_dgram(a: &PeerArgs) -> Result<(), IpcError> {
    let socket = UnixDatagram::unbound().map_err(io("open a Unix datagram socket"))?;
    socket
        .connect(&a.target)
        .map_err(io("connect the Unix datagram socket"))?;
    socket
        .set_write_timeout(Some(Duration::from_secs(5)))
        .map_err(io("set the write timeout"))?;
    let mut buf = vec![0u8; a.size];
    send_paced(a, &mut buf, 0, |b| {
        let k = socket.send(b)?;
        if k == b.len() {
            Ok(())
        } else {
            Err(std::io::Error::other(format!("sent {k} of {} B", b.len())))
        }
    })
}

fn send_unix_stream(a: &PeerArgs) -> Result<(), IpcError> {
    let mut stream = UnixStream::connect(&a.target).map_err(io("connect the Unix stream"))?;
    stream
        .set_write_timeout(Some(Duration::from_secs(5)))
        .map_err(io("set the write timeout"))?;
    let mut buf = vec![0u8; 8 + a.size];
    if let Some(len) = buf.get_mut(0..8) {
        len.copy_from_slice(&(a.size as u64).to_le_bytes());
    }
    send_paced(a, &mut buf, 8, |b| stream.write_all(b))
}

// ---------------------------------------------------------------------------------------------
// Threads of this process.

fn join<T>(h: std::thread::ScopedJoinHandle<'_, Result<T, IpcError>>) -> Result<T, IpcError> {
    h.join().unwrap_or(Err(IpcError::Panic))
}

fn threads_crossbeam(plan: &Plan) -> Result<Vec<u64>, IpcError> {
    let (tx, rx) = crossbeam_channel::bounded::<CommandSample>(1);
    let plan = *plan;
    std::thread::scope(|s| {
        let sender = std::thread::Builder::new()
            .name("bench-tx".into())
            .spawn_scoped(s, move || -> Result<(), IpcError> {
                if let Some(cpu) = plan.sender_cpu {
                    pin(cpu)?;
                }
                let never = AtomicBool::new(false);
                let mut next = now_ns();
                for seq in 0..plan.total {
                    // The previous message is taken (or the receiver has given up: it says why).
                    if spin_for(&never, IDLE_TIMEOUT_NS, || tx.is_empty().then_some(())).is_none() {
                        return Ok(());
                    }
                    let stamp = spin_until(next);
                    let msg = CommandSample {
                        seq,
                        publish_ns: stamp,
                        ..CommandSample::default()
                    };
                    if tx.send_timeout(msg, Duration::from_secs(1)).is_err() {
                        // The receiver is gone (it says why) or stuck (it times out).
                        return Ok(());
                    }
                    next = stamp.saturating_add(plan.period_ns);
                }
                Ok(())
            })
            .map_err(io("spawn the sender thread"))?;
        let receiver = std::thread::Builder::new()
            .name("bench-rx".into())
            .spawn_scoped(s, move || {
                if let Some(cpu) = plan.receiver_cpu {
                    pin(cpu)?;
                }
                collect(&plan, None, |c| {
                    match rx.recv_timeout(SLICE) {
                        Ok(m) => {
                            let t = now_ns();
                            c.push(m.seq, m.publish_ns, t);
                        }
                        Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
                        Err(crossbeam_channel::RecvTimeoutError::Disconnected) => c.eof = true,
                    }
                    Ok(())
                })
            })
            .map_err(io("spawn the receiver thread"))?;
        let received = join(receiver);
        join(sender)?;
        received
    })
}

/// Spins until `probe` gives a value, `abort` is set or `timeout_ns` passes (checked every
/// 1024 spins, so the clock is not read on the hot path).
#[inline]
fn spin_for<T>(
    abort: &AtomicBool,
    timeout_ns: u64,
    mut probe: impl FnMut() -> Option<T>,
) -> Option<T> {
    let mut spins = 0u32;
    let mut end = 0u64;
    loop {
        if let Some(v) = probe() {
            return Some(v);
        }
        spins = spins.wrapping_add(1);
        if spins % 1024 == 0 {
            let now = now_ns();
            if end == 0 {
                end = now.saturating_add(timeout_ns);
            } else if now > end || abort.load(Ordering::Relaxed) {
                return None;
            }
        }
        std::hint::spin_loop();
    }
}

fn threads_atomic(plan: &Plan) -> Result<Vec<u64>, IpcError> {
    // 0: empty (the receiver took the last stamp); otherwise the sender's stamp.
    let slot = AtomicU64::new(0);
    let abort = AtomicBool::new(false);
    // Which thread failed first (1 sender, 2 receiver): its error is the one to report.
    let first = AtomicU8::new(0);
    let plan = *plan;
    let (slot, abort, first) = (&slot, &abort, &first);
    std::thread::scope(|s| {
        let sender = std::thread::Builder::new()
            .name("bench-tx".into())
            .spawn_scoped(s, move || -> Result<(), IpcError> {
                let r = (|| {
                    if let Some(cpu) = plan.sender_cpu {
                        pin(cpu)?;
                    }
                    let mut next = now_ns();
                    for _ in 0..plan.total {
                        spin_for(abort, FIRST_TIMEOUT_NS, || {
                            (slot.load(Ordering::Acquire) == 0).then_some(())
                        })
                        .ok_or_else(|| IpcError::Timeout("waiting for the hand-back".into()))?;
                        let stamp = spin_until(next);
                        slot.store(stamp.max(1), Ordering::Release);
                        next = stamp.saturating_add(plan.period_ns);
                    }
                    Ok(())
                })();
                if r.is_err() {
                    let _ = first.compare_exchange(0, 1, Ordering::Relaxed, Ordering::Relaxed);
                    abort.store(true, Ordering::Relaxed);
                }
                r
            })
            .map_err(io("spawn the sender thread"))?;
        let receiver = std::thread::Builder::new()
            .name("bench-rx".into())
            .spawn_scoped(s, move || -> Result<Vec<u64>, IpcError> {
                let r = (|| {
                    if let Some(cpu) = plan.receiver_cpu {
                        pin(cpu)?;
                    }
                    let mut latencies = Vec::with_capacity(plan.n);
                    for seq in 0..plan.total {
                        let stamp = spin_for(abort, FIRST_TIMEOUT_NS, || {
                            let v = slot.load(Ordering::Acquire);
                            (v != 0).then_some(v)
                        })
                        .ok_or_else(|| IpcError::Timeout(format!("after {seq} stamps")))?;
                        let t = now_ns();
                        slot.store(0, Ordering::Release);
                        if seq >= plan.warmup {
                            latencies.push(t.saturating_sub(stamp));
                        }
                    }
                    Ok(latencies)
                })();
                if r.is_err() {
                    let _ = first.compare_exchange(0, 2, Ordering::Relaxed, Ordering::Relaxed);
                    abort.store(true, Ordering::Relaxed);
                }
                r
            })
            .map_err(io("spawn the receiver thread"))?;
        let sent = join(sender);
        let received = join(receiver);
        // The first error is the cause; the other thread's is its consequence.
        match (sent, received) {
            (Ok(()), Ok(l)) => Ok(l),
            (Err(e), Ok(_)) | (Ok(()), Err(e)) => Err(e),
            (Err(s), Err(r)) => Err(if first.load(Ordering::Relaxed) == 2 {
                r
            } else {
                s
            }),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(n: usize, sizes: Vec<usize>) -> IpcOptions {
        IpcOptions {
            n,
            sizes,
            pin: None,
        }
    }

    /// At most n latencies, at least `min` (UDP may drop on a loaded machine), all plausible.
    fn check(name: &str, lat: &[u64], n: usize, min: usize) {
        assert!(lat.len() <= n, "{name}: {} > {n}", lat.len());
        assert!(lat.len() >= min, "{name}: only {} of {n}", lat.len());
        assert!(lat.iter().all(|&l| l > 0), "{name}: a latency is 0");
        // Same machine, same clock: nothing here takes a second.
        assert!(lat.iter().all(|&l| l < 1_000_000_000), "{name}");
    }

    #[test]
    fn the_thread_transports_measure_n_positive_latencies() {
        let plan = Plan::new(&opts(300, vec![]), COMMAND_BYTES);
        // Neither can lose a message: the channel blocks, the atomic hands back.
        check(CROSSBEAM, &threads_crossbeam(&plan).unwrap(), 300, 300);
        check(ATOMIC, &threads_atomic(&plan).unwrap(), 300, 300);
    }

    #[test]
    fn peer_args_round_trip_and_bad_ones_are_errors() {
        let a = PeerArgs {
            kind: Kind::UnixStream,
            size: 4096,
            total: 202,
            period_ns: 32_048,
            cpu: Some(1),
            target: "/tmp/x=y/stream.sock".into(),
        };
        assert_eq!(PeerArgs::parse(&a.to_args()).unwrap(), a);
        let b = PeerArgs {
            cpu: None,
            kind: Kind::IceEvent,
            ..a.clone()
        };
        assert_eq!(PeerArgs::parse(&b.to_args()).unwrap(), b);
        for k in Kind::ALL {
            let c = PeerArgs {
                kind: k,
                ..a.clone()
            };
            assert_eq!(PeerArgs::parse(&c.to_args()).unwrap().kind, k);
        }
        assert!(matches!(peer(&[]), Err(IpcError::PeerArgs(_))));
        assert!(matches!(
            peer(&["kind=carrier-pigeon".into()]),
            Err(IpcError::PeerArgs(_))
        ));
        let mut short = a.to_args();
        short[1] = "size=4".into();
        assert!(matches!(
            PeerArgs::parse(&short),
            Err(IpcError::PeerArgs(_))
        ));
    }

    #[test]
    fn bad_options_are_errors() {
        let exe = Path::new("/nonexistent");
        assert!(matches!(
            run(&opts(0, vec![]), exe),
            Err(IpcError::Options(_))
        ));
        assert!(matches!(
            run(&opts(10, vec![8]), exe),
            Err(IpcError::Options(_))
        ));
    }

    #[test]
    fn a_peer_that_cannot_start_fails_or_sends_nothing_is_an_error_not_a_hang() {
        let start = std::time::Instant::now();
        let e = run(&opts(50, vec![]), Path::new("/nonexistent/gecko")).unwrap_err();
        assert!(
            matches!(&e, IpcError::In { source, .. } if matches!(**source, IpcError::Spawn { .. })),
            "{e}"
        );
        // `false bench-peer ...` exits 1 at once.
        let e = run(&opts(50, vec![]), Path::new("false")).unwrap_err();
        assert!(
            matches!(&e, IpcError::In { source, .. } if matches!(**source, IpcError::Peer(_))),
            "{e}"
        );
        // `true bench-peer ...` succeeds without sending anything.
        let e = run(&opts(50, vec![]), Path::new("true")).unwrap_err();
        assert!(
            matches!(&e, IpcError::In { source, .. } if matches!(**source, IpcError::NoSamples { received: 0 })),
            "{e}"
        );
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "{:?}",
            start.elapsed()
        );
    }

    #[test]
    fn every_transport_and_size_in_process() {
        let start = std::time::Instant::now();
        let n = 200;
        let samples = run_with(&opts(n, vec![64, 4096, 70_000]), &Launcher::Thread).unwrap();
        let names: Vec<&str> = samples.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                ICE_POLL,
                ICE_EVENT,
                UDP,
                UNIX_DGRAM,
                CROSSBEAM,
                ATOMIC,
                "iceoryx2 (polling) 64 B",
                "UDP loopback 64 B",
                "iceoryx2 (polling) 4096 B",
                "UDP loopback 4096 B",
                "iceoryx2 (polling) 70000 B",
                "Unix stream 70000 B",
            ]
        );
        assert_eq!(samples[0].payload_bytes, 168);
        assert_eq!(samples[5].payload_bytes, 8);
        assert_eq!(samples[11].payload_bytes, 70_000);
        for s in &samples {
            check(&s.name, &s.latencies_ns, n, n / 4);
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "{:?}",
            start.elapsed()
        );
    }

    #[test]
    fn pinning_to_a_cpu_that_does_not_exist_is_an_error() {
        let plan = Plan::new(
            &IpcOptions {
                n: 10,
                sizes: vec![],
                pin: Some((0, 100_000)),
            },
            COMMAND_BYTES,
        );
        assert!(matches!(threads_atomic(&plan), Err(IpcError::Pin { .. })));
        assert!(matches!(
            threads_crossbeam(&plan),
            Err(IpcError::Pin { .. })
        ));
    }
}
