//! The ground-station links' I/O (`mavlink.gcs_links`): every operation non-blocking and
//! bounded, done after the update's frames to the autopilot went out, so that a slow or
//! absent ground station never delays a command.
//!
//! * Out: the autopilot frames the peer gate accepted, at most `mavlink.gcs_rate_hz` of each
//!   message id ([`ForwardLimiter`]), re-framed under the autopilot's system, component and
//!   sequence number; and the bridge's own messages ([`GcsOutputs`]) as component 191. A
//!   frame a link does not take at once is dropped and counted.
//! * In: frames from a ground station are decoded and counted, and dropped unless
//!   `mavlink.gcs_forward_to_autopilot` (then, with `mavlink.gcs_signed`, only those signed
//!   with the key). They have their own decoders: they never reach the autopilot's peer
//!   gate or the node, so they can never pass for the autopilot's state or heartbeat.
//! * A udpin ground-station link answers whoever sent the newest frame it decoded.

use gecko_config::{LinkAddress, MavlinkParams};
use gecko_mavlink::codec::{signing_now, Decoder, Encoder, Frame, MAX_FRAME};
use gecko_mavlink::messages;
use gecko_mavlink::transport::{Link, Sent};
use gecko_mavlink::{SigningSetup, BRIDGE_COMPONENT_ID};
use gecko_msgs::LinkSample;
use gecko_runtime::ratelimit::RateLimit;
use mavlink::dialects::common::MavMessage;

use crate::gcs::{ForwardLimiter, GcsOutputs};

/// Autopilot frames queued for the ground stations in one update (beyond: dropped and
/// counted; at `gcs_rate_hz` per id only a few are due at a time).
const FORWARD_QUEUE: usize = 8;
/// Frames read from one ground-station link per read, once a millisecond (the rest waits
/// in the socket).
const READS_PER_READ: usize = 8;
/// Frames from the ground stations forwarded to the autopilot per update.
const TO_AUTOPILOT_PER_UPDATE: usize = 8;
/// The receive buffer \[bytes\].
const RECV_BYTES: usize = 2048;
/// How often the ground-station links are read \[ns\]: a ground station sends a few frames a
/// second, so reading them every millisecond, not at every 50 us poll, is plenty.
const READ_PERIOD_NS: u64 = 1_000_000;
/// How long a failed ground-station link waits before it is opened again \[ns\].
const REOPEN_NS: u64 = 1_000_000_000;

/// One ground-station link.
struct GcsLink {
    address: LinkAddress,
    link: Option<Link>,
    reopen_at_ns: u64,
    decoder: Decoder,
}

/// What the ground-station links counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GcsCounters {
    /// Frames sent, each link counted.
    pub sent: u64,
    /// Frames a link did not take.
    pub dropped: u64,
    /// Frames received (decoded) from the ground stations.
    pub received: u64,
    /// Of those, forwarded to the autopilot.
    pub to_autopilot: u64,
}

/// The ground-station links.
pub struct GcsLinks {
    links: Vec<GcsLink>,
    encoder: Encoder,
    limiter: ForwardLimiter,
    queue: Box<[[u8; MAX_FRAME]; FORWARD_QUEUE]>,
    queue_len: [usize; FORWARD_QUEUE],
    queued: usize,
    to_autopilot: Vec<Frame>,
    forward_to_autopilot: bool,
    require_signed: bool,
    system_id: u8,
    buf: Box<[u8]>,
    next_read_ns: u64,
    error_log: RateLimit,
    /// What was counted.
    pub counters: GcsCounters,
}

impl GcsLinks {
    /// Opens the ground-station links of `m` (none: nothing to do). A link that cannot be
    /// opened now is retried every second; it never stops the bridge.
    pub fn open(m: &MavlinkParams, signing: Option<&SigningSetup>) -> Self {
        let start = signing_now();
        let signing = signing.filter(|_| m.gcs_signed);
        let links = m
            .gcs_links
            .iter()
            .map(|a| {
                let link = Link::open(a)
                    .map_err(|e| {
                        tracing::error!("ground-station link {a}: {e}; retrying every second")
                    })
                    .ok();
                GcsLink {
                    address: a.clone(),
                    link,
                    reopen_at_ns: 0,
                    decoder: signing.map_or_else(|| Decoder::new(None), |s| s.decoder(start)),
                }
            })
            .collect();
        GcsLinks {
            links,
            encoder: signing.map_or_else(
                || Encoder::new(m.system_id, BRIDGE_COMPONENT_ID, None, 0),
                |s| s.encoder(m.system_id, BRIDGE_COMPONENT_ID),
            ),
            limiter: ForwardLimiter::new(m.gcs_rate_hz),
            queue: Box::new([[0; MAX_FRAME]; FORWARD_QUEUE]),
            queue_len: [0; FORWARD_QUEUE],
            queued: 0,
            to_autopilot: Vec::with_capacity(TO_AUTOPILOT_PER_UPDATE),
            forward_to_autopilot: m.gcs_forward_to_autopilot,
            require_signed: signing.is_some(),
            system_id: m.system_id,
            buf: vec![0; RECV_BYTES].into_boxed_slice(),
            next_read_ns: 0,
            error_log: RateLimit::per_second(),
            counters: GcsCounters::default(),
        }
    }

    /// Frames the ground-station links' decoders refused: CRC errors, and with
    /// `gcs_signed` unsigned, wrongly signed or replayed frames (logged at exit).
    pub fn refused(&self) -> u64 {
        self.links
            .iter()
            .map(|l| {
                let c = l.decoder.counters;
                c.crc_errors + c.signature_failures + c.replays
            })
            .sum()
    }

    /// Whether there is any ground-station link.
    pub fn is_empty(&self) -> bool {
        self.links.is_empty()
    }

    /// An autopilot frame the peer gate took, at `now`: queued for the ground stations if
    /// its message id is under the rate (else counted as throttled).
    pub fn offer(&mut self, f: &Frame, now: u64) {
        if self.links.is_empty() || !self.limiter.allow_frame(f, now) {
            return;
        }
        if self.queued == FORWARD_QUEUE {
            self.counters.dropped += 1;
            return;
        }
        let bytes = self.encoder.encode_as(f.header, &f.message);
        self.queue[self.queued][..bytes.len()].copy_from_slice(bytes);
        self.queue_len[self.queued] = bytes.len();
        self.queued += 1;
    }

    /// The link sample with the ground-station counters filled in.
    pub fn fill(&self, ls: &mut LinkSample) {
        ls.gcs_sent = self.counters.sent;
        ls.gcs_dropped = self.counters.dropped;
        ls.gcs_throttled = self.limiter.throttled;
        ls.gcs_received = self.counters.received;
        ls.gcs_to_autopilot = self.counters.to_autopilot;
    }

    /// Sends the queued autopilot frames and the bridge's own messages, and reads what the
    /// ground stations sent. `link` is the autopilot link's figures (for SYS_STATUS). The
    /// frames to forward to the autopilot are left in [`GcsLinks::take_for_autopilot`].
    pub fn write(&mut self, now: u64, out: &GcsOutputs, link: &LinkSample) {
        if self.links.is_empty() {
            return;
        }
        for l in &mut self.links {
            if l.link.is_none() && now >= l.reopen_at_ns {
                match Link::open(&l.address) {
                    Ok(open) => {
                        tracing::info!(link = %l.address, "ground-station link open");
                        l.link = Some(open);
                    }
                    Err(_) => l.reopen_at_ns = now + REOPEN_NS,
                }
            }
        }
        for i in 0..self.queued {
            let len = self.queue_len[i];
            let frame = self.queue[i];
            self.send_bytes(now, &frame[..len]);
        }
        self.queued = 0;
        if let Some(status) = out.heartbeat {
            self.send(now, &messages::onboard_heartbeat(status));
        }
        if let Some(s) = out.sys_status {
            let lost = link.seq_lost;
            let total = link.frames_ok + lost;
            let drop_rate = (lost * 10_000).checked_div(total).unwrap_or(0);
            let errors = link.crc_errors + link.signature_failures + link.replays;
            let sat = |n: u64| u16::try_from(n).unwrap_or(u16::MAX);
            self.send(
                now,
                &messages::sys_status(sat(drop_rate), sat(errors), s.errors_count),
            );
        }
        for t in out.texts.as_slice() {
            self.send(now, &messages::statustext_bytes(t.severity, t.text));
        }
        for v in out.values.as_slice() {
            self.send(
                now,
                &messages::named_value_float(v.time_boot_ms, v.name, v.value),
            );
        }
        if now >= self.next_read_ns {
            self.next_read_ns = now + READ_PERIOD_NS;
            self.receive(now);
        }
    }

    /// The ground stations' frames to forward to the autopilot (empty unless
    /// `gcs_forward_to_autopilot`); give the list back with [`GcsLinks::give_back`].
    pub fn take_for_autopilot(&mut self) -> Vec<Frame> {
        std::mem::take(&mut self.to_autopilot)
    }

    /// Returns the (sent) list, emptied, so that its room is kept.
    pub fn give_back(&mut self, mut list: Vec<Frame>) {
        list.clear();
        self.to_autopilot = list;
    }

    fn send(&mut self, now: u64, msg: &MavMessage) {
        let bytes = self.encoder.encode(msg);
        let frame_len = bytes.len();
        let mut frame = [0u8; MAX_FRAME];
        frame[..frame_len].copy_from_slice(bytes);
        self.send_bytes(now, &frame[..frame_len]);
    }

    /// Sends one frame on every open link, without waiting.
    fn send_bytes(&mut self, now: u64, frame: &[u8]) {
        for l in &mut self.links {
            let Some(link) = l.link.as_mut() else {
                self.counters.dropped += 1;
                continue;
            };
            match link.send(frame) {
                Ok(Sent::Ok) => self.counters.sent += 1,
                Ok(Sent::Dropped) => self.counters.dropped += 1,
                Err(e) => {
                    self.counters.dropped += 1;
                    if let Some(more) = self.error_log.allow(now) {
                        tracing::warn!(link = %l.address, more_since_last_line = more, "ground-station link I/O error: {e}; reopening in a second");
                    }
                    l.link = None;
                    l.reopen_at_ns = now + REOPEN_NS;
                }
            }
        }
    }

    /// Reads at most [`READS_PER_READ`] times from each link; counts the frames and keeps
    /// those to forward.
    fn receive(&mut self, now: u64) {
        for l in &mut self.links {
            let Some(link) = l.link.as_mut() else {
                continue;
            };
            for _ in 0..READS_PER_READ {
                let n = match link.recv(&mut self.buf) {
                    Ok(Some(n)) => n,
                    Ok(None) => break,
                    Err(e) => {
                        if let Some(more) = self.error_log.allow(now) {
                            tracing::warn!(link = %l.address, more_since_last_line = more, "ground-station link I/O error: {e}; reopening in a second");
                        }
                        l.link = None;
                        l.reopen_at_ns = now + REOPEN_NS;
                        break;
                    }
                };
                let mut decoded = false;
                let counters = &mut self.counters;
                let to_autopilot = &mut self.to_autopilot;
                let (forward, require_signed, system_id) = (
                    self.forward_to_autopilot,
                    self.require_signed,
                    self.system_id,
                );
                let mut handle = |f: Frame| {
                    decoded = true;
                    counters.received += 1;
                    // Never a frame that claims the vehicle's own system: only a ground
                    // station's, and (gcs_signed) only signed with the key.
                    let allowed = forward
                        && (!require_signed || f.signed)
                        && f.header.system_id != u32::from(system_id);
                    if allowed && to_autopilot.len() < TO_AUTOPILOT_PER_UPDATE {
                        counters.to_autopilot += 1;
                        to_autopilot.push(f);
                    } else if allowed {
                        counters.dropped += 1;
                    }
                };
                if link.is_datagram() {
                    l.decoder.push_datagram(&self.buf[..n], &mut handle);
                } else {
                    l.decoder.push_stream(&self.buf[..n], &mut handle);
                }
                if decoded {
                    if let Some(from) = link.last_sender() {
                        link.follow(from);
                    }
                }
            }
        }
    }
}
