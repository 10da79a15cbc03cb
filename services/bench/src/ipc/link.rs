//! What every transport shares: the [`Plan`] of one measurement, the two loops that drive a
//! transport ([`send_paced`] on the sending side, [`collect`] on the receiving side), the two
//! small traits a transport implements for them ([`Tx`], [`Rx`]), and the helpers around them
//! (the byte header, spinning on the clock, pinning, errors, temporary names).
//!
//! The loops own the pacing, the warm-up, the end and every timeout; a transport only moves
//! one message, so every transport is measured by the same code.

use std::io::ErrorKind;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use gecko_runtime::now_ns;

use super::peer::{Kind, SenderArgs};
use super::{IpcError, IpcOptions};

/// Pacing: the base period between two sends \[ns\] ...
const BASE_PERIOD_NS: u64 = 50_000;
/// ... plus this many picoseconds per payload byte (0.5 ns/B: 1 MiB every ~0.57 ms).
const PERIOD_PS_PER_BYTE: u64 = 500;
/// How long one receive step waits before the receiver looks at its peer and its clocks.
pub(super) const SLICE: Duration = Duration::from_millis(20);
/// The longest wait for the first message (process start, iceoryx2 node creation) \[ns\].
pub(super) const FIRST_TIMEOUT_NS: u64 = 10_000_000_000;
/// The receiver ends after this long without a message \[ns\].
const IDLE_TIMEOUT_NS: u64 = 1_000_000_000;

/// How one transport and size is measured.
#[derive(Debug, Clone, Copy)]
pub(super) struct Plan {
    /// Latencies to record (after the warm-up).
    pub n: usize,
    /// Messages the receiver drops first.
    pub warmup: u64,
    /// Messages sent: warm-up and n.
    pub total: u64,
    /// Time between two sends \[ns\].
    pub period_ns: u64,
    /// Payload of each message \[bytes\].
    pub size: usize,
    /// Where the sender runs.
    pub sender_cpu: Option<usize>,
    /// Where the receiver runs.
    pub receiver_cpu: Option<usize>,
    /// The receiver stops (with a partial sample) this long after it started \[ns\].
    pub budget_ns: u64,
}

impl Plan {
    pub fn new(opts: &IpcOptions, size: usize) -> Plan {
        let warmup = (opts.n as u64 / 100).max(2);
        let total = opts.n as u64 + warmup;
        let period_ns = BASE_PERIOD_NS + (size as u64).saturating_mul(PERIOD_PS_PER_BYTE) / 1000;
        // The expected duration four times over, plus slack for the start and the end.
        let expected = total.saturating_mul(period_ns).saturating_mul(4);
        Plan {
            n: opts.n,
            warmup,
            total,
            period_ns,
            size,
            sender_cpu: opts.pin.map(|p| p.0),
            receiver_cpu: opts.pin.map(|p| p.1),
            budget_ns: FIRST_TIMEOUT_NS
                .saturating_add(expected)
                .saturating_add(2 * IDLE_TIMEOUT_NS),
        }
    }

    /// The peer's arguments for sending this plan's messages over `kind` to `target`.
    pub fn sender_args(&self, kind: Kind, target: &str) -> SenderArgs {
        SenderArgs {
            kind,
            size: self.size,
            total: self.total,
            period_ns: self.period_ns,
            cpu: self.sender_cpu,
            target: target.to_string(),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The sending side.

/// The sending end of a transport, driven by [`send_paced`].
pub(super) trait Tx {
    /// Sends message `seq`: prepares it (a loan, the payload written), then calls `stamp`,
    /// which waits for the message's send time and returns it, writes that stamp and `seq`
    /// into the message and sends it at once. Returns the stamp.
    fn send(&mut self, seq: u64, stamp: impl FnOnce() -> u64) -> Result<u64, IpcError>;
}

/// Sends messages `0..total`, one every `period_ns` (from the previous stamp), spinning on the
/// clock in between.
pub(super) fn send_paced(tx: &mut impl Tx, total: u64, period_ns: u64) -> Result<(), IpcError> {
    let mut next = now_ns();
    for seq in 0..total {
        let stamp = tx.send(seq, || spin_until(next))?;
        next = stamp.saturating_add(period_ns);
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// The receiving side.

/// The receiving end of a transport, driven by [`collect`].
pub(super) trait Rx {
    /// Called once, after the sender was started and before the first [`Rx::step`]: a
    /// connection-based transport accepts its sender here.
    fn connect(&mut self, _sender: &mut dyn SenderStatus) -> Result<(), IpcError> {
        Ok(())
    }

    /// Waits up to about one [`SLICE`] and hands what arrived to `c` ([`Collector::push`],
    /// stamped right after the receive call handed the message over), or sets
    /// [`Collector::eof`] when the sender closed the transport.
    fn step(&mut self, c: &mut Collector) -> Result<(), IpcError>;
}

/// What the receiver can learn about its sender while it waits.
pub(super) trait SenderStatus {
    /// How the sender ended: Ok, or Err with its reason; None while it runs.
    fn ended(&mut self) -> Option<Result<(), String>>;
}

/// The receiver's record of one measurement.
pub(super) struct Collector {
    n: usize,
    warmup: u64,
    total: u64,
    latencies: Vec<u64>,
    received: u64,
    last_rx_ns: u64,
    /// The last message arrived.
    done: bool,
    /// The sender closed the stream or the channel.
    pub eof: bool,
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

    /// Message `seq`, stamped `stamp_ns` by the sender, arrived at `rx_ns`.
    #[inline]
    pub fn push(&mut self, seq: u64, stamp_ns: u64, rx_ns: u64) {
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

/// What [`collect`] measured.
#[derive(Debug)]
pub(super) struct Collected {
    /// One-way latencies \[ns\], in arrival order, warm-up dropped.
    pub latencies: Vec<u64>,
    /// Why the receiver stopped before the last message, if it did.
    pub partial: Option<String>,
}

/// Steps `rx` until the last message, the sender's end, a silence of 1 s or the plan's
/// budget. Running out of time with latencies in hand gives a partial [`Collected`]; a sender
/// that failed, a first message that never came, or no latency at all is an error.
pub(super) fn collect(
    plan: &Plan,
    rx: &mut impl Rx,
    sender: &mut dyn SenderStatus,
) -> Result<Collected, IpcError> {
    let start = now_ns();
    let deadline = start.saturating_add(plan.budget_ns);
    let mut c = Collector::new(plan);
    let progress = |c: &Collector| format!("after {} of {} messages", c.received, plan.total);
    let partial = loop {
        let before = c.received;
        rx.step(&mut c)?;
        if c.done {
            break None;
        }
        let now = now_ns();
        if now > deadline {
            break Some(IpcError::Timeout(progress(&c)));
        }
        if c.received != before {
            continue;
        }
        // Nothing arrived for a whole slice.
        if c.eof {
            break None;
        }
        match sender.ended() {
            Some(Err(reason)) => return Err(IpcError::Peer(reason)),
            Some(Ok(())) => break None,
            None => {}
        }
        if c.received == 0 {
            if now > start.saturating_add(FIRST_TIMEOUT_NS) {
                return Err(IpcError::Timeout("waiting for the first message".into()));
            }
        } else if now > c.last_rx_ns.saturating_add(IDLE_TIMEOUT_NS) {
            break Some(IpcError::Timeout(format!(
                "waiting {} s for the next message {}",
                IDLE_TIMEOUT_NS / 1_000_000_000,
                progress(&c)
            )));
        }
    };
    if c.latencies.is_empty() {
        return Err(partial.unwrap_or(IpcError::NoSamples {
            received: c.received,
        }));
    }
    Ok(Collected {
        latencies: c.latencies,
        partial: partial.map(|e| e.to_string()),
    })
}

// ---------------------------------------------------------------------------------------------
// The byte header, the clock, threads.

/// Writes the header of a byte payload: stamp (0..8) and sequence number (8..16).
pub(super) fn write_header(buf: &mut [u8], stamp_ns: u64, seq: u64) {
    if let Some(h) = buf.get_mut(0..8) {
        h.copy_from_slice(&stamp_ns.to_le_bytes());
    }
    if let Some(h) = buf.get_mut(8..16) {
        h.copy_from_slice(&seq.to_le_bytes());
    }
}

/// The little-endian u64 at `at`, if `buf` holds one there.
pub(super) fn read_u64(buf: &[u8], at: usize) -> Option<u64> {
    let bytes: [u8; 8] = buf.get(at..at + 8)?.try_into().ok()?;
    Some(u64::from_le_bytes(bytes))
}

/// (stamp, seq) of a byte payload of exactly `size` bytes.
pub(super) fn read_header(buf: &[u8], size: usize) -> Result<(u64, u64), IpcError> {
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

/// Spins until CLOCK_MONOTONIC reaches `t_ns`; returns the time read last (>= `t_ns`).
#[inline]
pub(super) fn spin_until(t_ns: u64) -> u64 {
    loop {
        let now = now_ns();
        if now >= t_ns {
            return now;
        }
        std::hint::spin_loop();
    }
}

/// Spins until `probe` gives a value, `stop` is set or `timeout_ns` passes (both checked every
/// 1024 spins, so the clock is not read on the hot path).
#[inline]
pub(super) fn spin_for<T>(
    stop: &AtomicBool,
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
            } else if now > end || stop.load(Ordering::Relaxed) {
                return None;
            }
        }
        std::hint::spin_loop();
    }
}

/// A receive timeout (or an interrupted wait): nothing arrived in this slice.
pub(super) fn is_timeout(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
    )
}

/// Runs `f` on a thread of its own, pinned to `cpu` (so the caller's affinity stays as it is).
pub(super) fn on_thread<T: Send>(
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
pub(super) fn pin(cpu: usize) -> Result<(), IpcError> {
    let mut set = nix::sched::CpuSet::new();
    set.set(cpu)
        .and_then(|()| nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set))
        .map_err(|source| IpcError::Pin { cpu, source })
}

// ---------------------------------------------------------------------------------------------
// Errors and names.

/// An [`IpcError::Io`] maker for `map_err`.
pub(super) fn io(what: &str) -> impl FnOnce(std::io::Error) -> IpcError + '_ {
    move |source| IpcError::Io {
        what: what.to_string(),
        source,
    }
}

/// An [`IpcError::Iceoryx`] maker for `map_err`.
pub(super) fn ice<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> IpcError + '_ {
    move |e| IpcError::Iceoryx {
        what: what.to_string(),
        reason: format!("{e:?}"),
    }
}

/// A name no other run (in this or another process) uses.
pub(super) fn unique_tag() -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    format!(
        "gecko-bench-{}-{}-{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed),
        now_ns() % 1_000_000_000
    )
}

/// A temporary directory for socket files, removed on drop.
pub(super) struct TempDir(PathBuf);

impl TempDir {
    pub fn new() -> Result<TempDir, IpcError> {
        let path = std::env::temp_dir().join(unique_tag());
        std::fs::create_dir(&path).map_err(|source| IpcError::Io {
            what: format!("create {}", path.display()),
            source,
        })?;
        Ok(TempDir(path))
    }

    /// `name` in the directory, and the same as the string the peer gets.
    pub fn file(&self, name: &str) -> Result<(PathBuf, String), IpcError> {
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
