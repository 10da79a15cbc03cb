//! The sim-autopilot's I/O: the MAVLink link (with its decoder and encoder), the optional
//! ground-station stream, and the recorder's iceoryx2 topics. No decisions but the peer gate
//! (only the configured bridge's frames, from its address, pass:
//! [`gecko_mavlink::peer::PeerGate`]) and one protocol echo: a TIMESYNC request is answered
//! as it arrives ([`timesync_reply`]).
//!
//! The ground-station stream (`mavlink.autopilot_gcs_link`) is unsigned and takes any sender
//! but one that claims this autopilot's own identity (a reflection). It is read at most once
//! a millisecond and after the offboard link, so that it never delays a set-point, and its
//! I/O errors are logged and counted, never fatal: a ground station that goes away does not
//! end the run.

use gecko_mavlink::codec::{signing_now, Decoder, Encoder, Frame, RxCounters, MAX_FRAME};
use gecko_mavlink::endpoint::Endpoint;
use gecko_mavlink::peer::{PeerCounters, PeerIdentity};
use gecko_mavlink::transport::{Link, Sent};
use gecko_mavlink::BRIDGE_COMPONENT_ID;
use gecko_runtime::executor::Ports;
use gecko_runtime::{make_node, now_ns, publisher, topic, IpcNode, Publisher};
use mavlink::dialects::common::MavMessage;

use gecko_runtime::ratelimit::RateLimit;

use crate::node::{
    timesync_reply, AutopilotInputs, AutopilotNode, AutopilotOutputs, LinkId, StateSent,
};
use crate::{AutopilotError, Settings};

/// How often the ground-station stream is read \[ns\].
const GCS_READ_NS: u64 = 1_000_000;

/// Datagrams (or stream reads) taken from the ground-station stream per read: a ground
/// station sends a few messages a millisecond at most, and a flood from it can take no
/// more than this much of the inbox before the next update empties it.
const GCS_READS: usize = 8;

/// The ground-station stream: its link and codec.
struct GcsLink {
    link: Link,
    decoder: Decoder,
    encoder: Encoder,
    own: (u8, u8),
    next_read_ns: u64,
    errors: u64,
    error_log: RateLimit,
}

impl GcsLink {
    fn send(&mut self, msg: &MavMessage, now: u64) -> bool {
        match self.link.send(self.encoder.encode(msg)) {
            Ok(Sent::Ok) => true,
            Ok(Sent::Dropped) => false,
            Err(e) => {
                self.error(now, &e);
                false
            }
        }
    }

    fn error(&mut self, now: u64, e: &std::io::Error) {
        self.errors += 1;
        if let Some(more) = self.error_log.allow(now) {
            tracing::warn!(
                errors = self.errors,
                more_since_last_line = more,
                "ground-station stream: {e}"
            );
        }
    }
}

/// Bytes taken from the link per read.
const RECV_BYTES: usize = 4096;

/// The smallest MAVLink 2 frame: 10 header bytes, an empty payload, the CRC.
const MIN_FRAME: usize = 12;

/// The most frames one read can complete (its bytes and the rest of a frame begun before).
const MAX_FRAMES_PER_READ: usize = (RECV_BYTES + MAX_FRAME) / MIN_FRAME;

/// The link, its codec and the recorder's topics (`<prefix>/rig/state`,
/// `<prefix>/rig/truth`, `<prefix>/health`).
pub struct AutopilotPorts {
    node: IpcNode,
    link: Link,
    /// The link end's codec, peer gate and signing state.
    end: Endpoint,
    buf: Box<[u8]>,
    rig_state: Publisher<topic::State>,
    truth: Publisher<topic::Truth>,
    health: Publisher<topic::Health>,
    state_sent: Option<StateSent>,
    send_dropped: u64,
    gcs: Option<GcsLink>,
}

impl AutopilotPorts {
    /// Opens the link of `settings` and the topics under `prefix`.
    pub fn open(settings: &Settings, prefix: &str) -> Result<Self, AutopilotError> {
        let m = &settings.mavlink;
        // Before the link opens: whatever it then reads was stamped after this.
        let start = signing_now();
        let link = Link::open(&settings.link)?;
        let gcs = match &m.autopilot_gcs_link {
            Some(a) => Some(GcsLink {
                link: Link::open(a)?,
                // As a PX4 with signing on: every link takes only frames signed with the key
                // (a ground station without it is refused, counted as signature failures).
                // Its telemetry goes out unsigned: signed with the offboard link's key and
                // link id it would be a stream that could be replayed into that link.
                decoder: settings
                    .signing
                    .as_ref()
                    .map_or_else(|| Decoder::new(None), |s| s.decoder(start)),
                encoder: Encoder::new(m.system_id, m.autopilot_component_id, None, 0),
                own: (m.system_id, m.autopilot_component_id),
                next_read_ns: 0,
                errors: 0,
                error_log: RateLimit::per_second(),
            }),
            None => None,
        };
        let rig_prefix = format!("{prefix}/rig");
        let node = make_node("gecko-sim-autopilot")?;
        Ok(AutopilotPorts {
            rig_state: publisher::<topic::State>(&node, &rig_prefix)?,
            truth: publisher::<topic::Truth>(&node, &rig_prefix)?,
            health: publisher::<topic::Health>(&node, prefix)?,
            node,
            link,
            end: Endpoint::new(
                PeerIdentity {
                    peer: (m.system_id, BRIDGE_COMPONENT_ID),
                    own: (m.system_id, m.autopilot_component_id),
                    signed: settings.signing.is_some(),
                    silence_ns: m.offboard_loss_timeout_ns,
                },
                settings.signing.as_ref(),
                start,
            ),
            buf: vec![0u8; RECV_BYTES].into_boxed_slice(),
            state_sent: None,
            send_dropped: 0,
            gcs,
        })
    }

    /// The ground-station stream's receive counters (`None`: no such stream).
    pub fn gcs_counters(&self) -> Option<RxCounters> {
        self.gcs.as_ref().map(|g| g.decoder.counters)
    }

    /// Reads the ground-station stream into `inputs`, once a millisecond, leaving room for
    /// a read of the offboard link.
    fn read_gcs(&mut self, now: u64, inputs: &mut AutopilotInputs) {
        let Some(g) = self.gcs.as_mut() else {
            return;
        };
        if now < g.next_read_ns {
            return;
        }
        g.next_read_ns = now + GCS_READ_NS;
        for _ in 0..GCS_READS {
            if inputs.room() < MAX_FRAMES_PER_READ {
                break;
            }
            let n = match g.link.recv(&mut self.buf) {
                Ok(Some(n)) => n,
                Ok(None) => break,
                Err(e) => {
                    g.error(now, &e);
                    break;
                }
            };
            if let Some(from) = g.link.last_sender() {
                // A udpin stream answers whoever spoke last.
                g.link.follow(from);
            }
            let own = g.own;
            let mut reply = None;
            let mut take = |f: Frame| {
                if (f.header.system_id as u8, f.header.component_id) == own {
                    return;
                }
                match timesync_reply(&f, now) {
                    Some(r) => reply = Some(r),
                    None => inputs.push_from(f, now, LinkId::Gcs),
                }
            };
            if g.link.is_datagram() {
                g.decoder.push_datagram(&self.buf[..n], &mut take);
            } else {
                g.decoder.push_stream(&self.buf[..n], &mut take);
            }
            if let Some(r) = reply {
                g.send(&r, now);
            }
        }
    }

    /// The receive path's counters.
    pub fn rx_counters(&self) -> &RxCounters {
        self.end.rx_counters()
    }

    /// What the peer gate refused, by reason.
    pub fn peer_counters(&self) -> PeerCounters {
        self.end.peer_counters()
    }

    /// Saves the signing timestamps now (at exit); a failure is logged.
    pub fn save_signing_state(&mut self) {
        self.end.save_signing_state();
    }

    /// Frames that could not be sent (the link's buffer was full).
    pub fn send_dropped(&self) -> u64 {
        self.send_dropped
    }

    fn send(&mut self, msg: &MavMessage) -> Result<(), AutopilotError> {
        if self.link.send(self.end.encoder().encode(msg))? == Sent::Dropped {
            self.send_dropped += 1;
        }
        Ok(())
    }
}

impl Ports<AutopilotNode> for AutopilotPorts {
    type Error = AutopilotError;

    /// Takes the frames that are there, each stamped as it is read; stops while the inbox
    /// has no room for a whole read (the rest waits in the link's buffer).
    fn read(&mut self, _now_ns: u64, inputs: &mut AutopilotInputs) -> Result<(), AutopilotError> {
        if let Some(s) = self.state_sent.take() {
            inputs.state_sent = Some(s);
        }
        while inputs.room() >= MAX_FRAMES_PER_READ {
            let mut reply = None;
            // Only the bridge's frames (signed, with signing on), from its address.
            let read = self
                .end
                .receive(
                    &mut self.link,
                    &mut self.buf,
                    now_ns,
                    |f, now| match timesync_reply(&f, now) {
                        Some(r) => reply = Some(r),
                        None => inputs.push(f, now),
                    },
                )?;
            if read.is_none() {
                break;
            }
            if let Some(r) = reply {
                self.send(&r)?;
            }
        }
        self.read_gcs(now_ns(), inputs);
        Ok(())
    }

    fn write(&mut self, tick_ns: u64, out: &AutopilotOutputs) -> Result<(), AutopilotError> {
        self.end.tick_signing(tick_ns);
        if let Some(s) = &out.state {
            self.send(&s.attitude)?;
            self.send(&s.position)?;
            self.state_sent = Some(StateSent {
                step: s.step,
                sent_ns: now_ns(),
            });
        }
        if let Some(t) = out.truth {
            self.truth.publish(t)?;
        }
        if let Some(s) = out.rig_state {
            self.rig_state.publish(s)?;
        }
        if let Some(h) = &out.heartbeat {
            self.send(h)?;
            if let Some(g) = self.gcs.as_mut() {
                g.send(h, tick_ns);
            }
        }
        for (link, m) in out.messages.iter() {
            match link {
                LinkId::Offboard => self.send(m)?,
                LinkId::Gcs => {
                    if let Some(g) = self.gcs.as_mut() {
                        g.send(m, tick_ns);
                    }
                }
            }
        }
        if let Some(h) = out.health {
            self.health.publish(h)?;
        }
        Ok(())
    }

    fn interrupted(&self) -> bool {
        self.node.wait(std::time::Duration::ZERO).is_err()
    }

    /// Blocks on the link's socket (or pty): a datagram wakes the loop at once.
    fn wait_until(&mut self, deadline_ns: u64) -> bool {
        let link = Some(&self.link);
        gecko_runtime::rt::wait_until_ns(deadline_ns, |left| {
            link.and_then(|l| l.wait_readable(left))
        })
    }
}
