//! The bridge's I/O: the MAVLink link (UDP or serial, non-blocking) with its framing, and the
//! iceoryx2 ports. No decisions beyond keeping the link open: an I/O error closes it, it is
//! reopened every second, and the node is told.

use gecko_config::{LinkAddress, MavlinkParams};
use gecko_mavlink::codec::{signing_now, Frame, RxCounters, MAX_FRAME};
use gecko_mavlink::endpoint::Endpoint;
use gecko_mavlink::messages;
use gecko_mavlink::peer::{PeerCounters, PeerIdentity};
use gecko_mavlink::transport::{Link, Sent};
use gecko_mavlink::{SigningSetup, BRIDGE_COMPONENT_ID};
use gecko_msgs::LinkSample;
use gecko_runtime::executor::Ports;
use gecko_runtime::{make_node, publisher, subscriber, topic, IpcNode, Publisher, Subscriber};
use mavlink::dialects::common::MavMessage;

use crate::gcs_link::GcsLinks;
use crate::node::{BridgeInputs, BridgeNode, BridgeOutputs, FrameInbox};
use crate::BridgeError;

/// The receive buffer: one datagram, or one read of a stream \[bytes\].
const RECV_BYTES: usize = 4096;
/// A stream link (serial, pty) is read this much at a time \[bytes\]: 2.5 MB/s at the 50 us
/// poll, far above any baud rate.
const STREAM_CHUNK: usize = 256;
/// The smallest MAVLink 2 frame: header, empty payload, CRC \[bytes\].
const MIN_FRAME: usize = 12;
/// The frames one stream read can complete: the chunk plus a frame's worth left from the
/// read before.
const FRAMES_PER_STREAM_READ: usize = (STREAM_CHUNK + MAX_FRAME) / MIN_FRAME + 1;
/// How long a failed link waits before it is opened again \[ns\].
const REOPEN_NS: u64 = 1_000_000_000;

/// The bridge's link and iceoryx2 ports.
pub struct BridgePorts {
    node: IpcNode,
    commands: Subscriber<topic::Command>,
    state: Publisher<topic::State>,
    health: Publisher<topic::Health>,
    link_topic: Publisher<topic::Link>,
    address: LinkAddress,
    link: Option<Link>,
    reopen_at_ns: u64,
    failed: bool,
    /// The link end's codec, peer gate and signing state.
    end: Endpoint,
    buf: Box<[u8]>,
    commands_sent: u64,
    send_dropped: u64,
    /// The ground-station links (`mavlink.gcs_links`; none: nothing to do).
    gcs: GcsLinks,
    /// The autopilot (system, component), the target of the offboard start-up.
    autopilot: (u8, u8),
}

impl BridgePorts {
    /// Opens the link of `m` (first: a UDP port is bound before any topic exists), then the
    /// bridge's topics under `prefix`. With `signing`, frames are signed and only frames
    /// signed with its key, stamped after this start and after its saved timestamps, are
    /// accepted.
    pub fn open(
        m: &MavlinkParams,
        signing: Option<&SigningSetup>,
        prefix: &str,
    ) -> Result<Self, BridgeError> {
        // Before the link opens: whatever it then reads was stamped after this.
        let start = signing_now();
        let link = Link::open(&m.bridge_link)?;
        let node = make_node("gecko-bridge")?;
        Ok(BridgePorts {
            commands: subscriber::<topic::Command>(&node, prefix, 1)?,
            state: publisher::<topic::State>(&node, prefix)?,
            health: publisher::<topic::Health>(&node, prefix)?,
            link_topic: publisher::<topic::Link>(&node, prefix)?,
            node,
            address: m.bridge_link.clone(),
            link: Some(link),
            reopen_at_ns: 0,
            failed: false,
            end: Endpoint::new(
                PeerIdentity {
                    peer: (m.system_id, m.autopilot_component_id),
                    own: (m.system_id, BRIDGE_COMPONENT_ID),
                    signed: signing.is_some(),
                    silence_ns: m.heartbeat_timeout_ns,
                },
                signing,
                start,
            ),
            buf: vec![0u8; RECV_BYTES].into_boxed_slice(),
            commands_sent: 0,
            send_dropped: 0,
            gcs: GcsLinks::open(m, signing),
            autopilot: (m.system_id, m.autopilot_component_id),
        })
    }

    /// What the receive path counted.
    pub fn rx_counters(&self) -> RxCounters {
        *self.end.rx_counters()
    }

    /// What the peer gate refused, by reason.
    pub fn peer_counters(&self) -> PeerCounters {
        self.end.peer_counters()
    }

    /// Saves the signing timestamps now (at exit); a failure is logged.
    pub fn save_signing_state(&mut self) {
        self.end.save_signing_state();
    }

    /// The ground-station links' counters and their decoders' refusals.
    pub fn gcs_counters(&self) -> (crate::GcsCounters, u64) {
        (self.gcs.counters, self.gcs.refused())
    }

    /// Frames the link refused for want of room (a full buffer, or udpin before a peer).
    pub fn send_dropped(&self) -> u64 {
        self.send_dropped
    }

    /// `ls` with the link's own counters filled in.
    pub fn with_link_counters(&self, mut ls: LinkSample) -> LinkSample {
        let c = *self.end.rx_counters();
        let peer = self.end.peer_counters();
        ls.frames_ok = c.frames_ok;
        ls.crc_errors = c.crc_errors + c.truncated + c.bad_flags + c.decode_errors;
        ls.unknown_ids = c.unknown_ids;
        ls.seq_lost = c.seq_lost;
        ls.signature_failures = c.signature_failures;
        ls.peer_refused = peer.refused();
        ls.peer_address_changes = peer.address_changes;
        ls.replays = c.replays;
        ls.commands_sent = self.commands_sent;
        self.gcs.fill(&mut ls);
        ls
    }

    /// Closes the failed link; it is reopened after [`REOPEN_NS`].
    fn fail(&mut self, now: u64, e: &std::io::Error) {
        tracing::error!(link = %self.address, "link I/O error: {e}; reopening every second");
        self.link = None;
        self.reopen_at_ns = now + REOPEN_NS;
        self.failed = true;
    }

    fn reopen(&mut self, now: u64) {
        if self.link.is_some() || now < self.reopen_at_ns {
            return;
        }
        match Link::open(&self.address) {
            Ok(l) => {
                tracing::info!(link = %self.address, "link reopened");
                self.link = Some(l);
            }
            Err(e) => {
                tracing::debug!("cannot reopen the link yet: {e}");
                self.reopen_at_ns = now + REOPEN_NS;
            }
        }
    }

    /// Decodes what the link has into `frames`, until it has nothing more or the inbox has
    /// no room for what one more read can complete.
    fn receive(&mut self, now: u64, frames: &mut FrameInbox) -> std::io::Result<()> {
        let Some(link) = self.link.as_mut() else {
            return Ok(());
        };
        let datagram = link.is_datagram();
        let (len, room) = if datagram {
            // Each datagram of gecko's peers carries one frame; a datagram with more than
            // the room has its extra frames dropped and counted.
            (RECV_BYTES, 1)
        } else {
            (STREAM_CHUNK, FRAMES_PER_STREAM_READ)
        };
        while frames.room() >= room {
            let gcs = &mut self.gcs;
            // Only the autopilot's frames (signed, with signing on), from its address, reach
            // the node and the ground stations.
            let read = self.end.receive(
                link,
                &mut self.buf[..len],
                || now,
                |f, at| {
                    gcs.offer(&f, at);
                    frames.push(f, at);
                },
            )?;
            if read.is_none() {
                break;
            }
        }
        Ok(())
    }

    /// Routes a ground station's frame to the autopilot under its own header (only with
    /// `mavlink.gcs_forward_to_autopilot`).
    fn send_routed(&mut self, now: u64, f: &Frame) {
        let Some(link) = self.link.as_mut() else {
            return;
        };
        match link.send(self.end.encoder().encode_as(f.header, &f.message)) {
            Ok(Sent::Ok) => {}
            Ok(Sent::Dropped) => self.send_dropped += 1,
            Err(e) => self.fail(now, &e),
        }
    }

    /// Sends one message if the link is open; `None` if it is closed or just failed.
    fn send(&mut self, now: u64, msg: &MavMessage) -> Option<Sent> {
        let link = self.link.as_mut()?;
        match link.send(self.end.encoder().encode(msg)) {
            Ok(sent) => {
                if sent == Sent::Dropped {
                    self.send_dropped += 1;
                }
                Some(sent)
            }
            Err(e) => {
                self.fail(now, &e);
                None
            }
        }
    }
}

impl Ports<BridgeNode> for BridgePorts {
    type Error = BridgeError;

    fn read(&mut self, now_ns: u64, inputs: &mut BridgeInputs) -> Result<(), BridgeError> {
        while let Some(r) = self.commands.receive()? {
            inputs.commands.push(r);
        }
        self.reopen(now_ns);
        if let Err(e) = self.receive(now_ns, &mut inputs.frames) {
            self.fail(now_ns, &e);
        }
        inputs.link_failed |= std::mem::take(&mut self.failed);
        inputs.link_open = self.link.is_some();
        Ok(())
    }

    fn write(&mut self, now_ns: u64, out: &BridgeOutputs) -> Result<(), BridgeError> {
        for s in out.states.as_slice() {
            self.state.publish(*s)?;
        }
        for a in out.timesync_answers.as_slice() {
            self.send(now_ns, &a.message());
        }
        if let Some(c) = &out.command {
            if self.send(now_ns, &c.message()) == Some(Sent::Ok) {
                self.commands_sent += 1;
            }
        }
        if out.heartbeat {
            self.send(now_ns, &messages::bridge_heartbeat());
        }
        let (sys, comp) = self.autopilot;
        for m in out.offboard.messages(sys, comp) {
            self.send(now_ns, &m);
        }
        if let Some(r) = &out.timesync_request {
            self.send(now_ns, &r.message());
        }
        // The ground stations after everything for the autopilot: they never delay it.
        if !self.gcs.is_empty() {
            let ls = self.with_link_counters(LinkSample::default());
            self.gcs.write(now_ns, &out.gcs, &ls);
            let routed = self.gcs.take_for_autopilot();
            for f in &routed {
                self.send_routed(now_ns, f);
            }
            self.gcs.give_back(routed);
        }
        if let Some(ls) = out.link {
            self.link_topic.publish(self.with_link_counters(ls))?;
        }
        if let Some(h) = out.health {
            self.health.publish(h)?;
        }
        self.end.tick_signing(now_ns);
        Ok(())
    }

    fn interrupted(&self) -> bool {
        self.node.wait(std::time::Duration::ZERO).is_err()
    }

    /// Blocks on the link's socket (or pty): a datagram wakes the loop at once.
    fn wait_until(&mut self, deadline_ns: u64) -> bool {
        let link = self.link.as_ref();
        gecko_runtime::rt::wait_until_ns(deadline_ns, |left| {
            link.and_then(|l| l.wait_readable(left))
        })
    }
}
