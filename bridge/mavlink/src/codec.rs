//! MAVLink 2 framing with counters: the receive path that turns untrusted bytes into
//! messages, and the send path that numbers and (optionally) signs frames.
//!
//! MAVLink 1 frames (marker 0xFE) are decoded too when signing is off, as PX4 and the ground
//! stations do (QGroundControl and MAVProxy start a link in MAVLink 1 until they hear
//! MAVLink 2); with signing on they cannot be authenticated and are refused and counted
//! (`v1_refused`). The send path always speaks MAVLink 2.
//!
//! The mavlink crate's own readers drop bad frames silently; the bridge must count what it
//! drops (CRC errors, unknown ids, lost frames, signature failures, replays), so it scans the
//! bytes itself and leaves the rest to the crate: header fields, CRC with the dialect's extra
//! CRC, the signature's SHA-256 and payload decoding.
//!
//! Signing timestamps are gecko's ([`Signer`], [`Verifier`]) rather than the crate's, so that
//! they can be kept across restarts ([`SigningState`], saved by [`crate::signing_state`]): a
//! frame is accepted only if its timestamp is newer than the last one accepted from its stream
//! (link id, system, component) and than the receiver's start, and the sent timestamp resumes
//! above the saved one. (The crate's state starts from zero at each start and accepts any new
//! stream stamped within the last minute: a frame recorded before a restart passes after it.)
//!
//! Nothing here allocates per frame: the scan buffer is allocated once, decoded messages live
//! on the stack, and the signing streams are a fixed table.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

/// MAVLink 2's start-of-frame marker.
pub const STX_V2: u8 = 0xFD;
/// MAVLink 1's start-of-frame marker.
pub const STX_V1: u8 = 0xFE;
/// MAVLink 1's header after the marker: length, sequence, system, component, message id.
const HEADER_V1: usize = 6;
/// The largest MAVLink 2 frame: marker, 9-byte header, 255-byte payload, CRC, signature.
pub const MAX_FRAME: usize = 1 + 9 + 255 + 2 + 13;
const HEADER: usize = 10;
const SIGNATURE: usize = 13;
const IFLAG_SIGNED: u8 = 0x01;

/// What the receive path counted. Every byte that arrives ends in a good frame, a counted
/// bad frame (a refused candidate counts its marker byte), or `junk_bytes`; so no more counts
/// than bytes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RxCounters {
    /// Frames that passed CRC (and signature) and decoded.
    pub frames_ok: u64,
    /// Frames whose CRC did not match.
    pub crc_errors: u64,
    /// Frames with a message id outside the dialect.
    pub unknown_ids: u64,
    /// Frames with incompatibility flags other than "signed" (not MAVLink 2 as we speak it).
    pub bad_flags: u64,
    /// Frames refused by signing: unsigned, or not signed with the key.
    pub signature_failures: u64,
    /// Frames signed with the key but not newer than the last accepted one of their stream
    /// (or than the receiver's start): replayed, or delayed past that.
    pub replays: u64,
    /// Frames that passed CRC but whose payload did not decode (e.g. a bad enum value).
    pub decode_errors: u64,
    /// Frames cut short at the end of a datagram.
    pub truncated: u64,
    /// Frames lost, from gaps in each sender's sequence numbers.
    pub seq_lost: u64,
    /// Bytes outside any frame (noise, or the rest of a refused candidate).
    pub junk_bytes: u64,
    /// MAVLink 1 frames (good CRC) refused because signing is on: MAVLink 1 has no signature.
    pub v1_refused: u64,
    /// MAVLink 1 frames that passed CRC and decoded (signing off; also in `frames_ok`).
    pub v1_frames: u64,
}

/// MAVLink 2 signing's epoch, 2015-01-01T00:00:00Z, in Unix seconds.
const SIGNING_EPOCH_UNIX_S: u64 = 1_420_070_400;

/// Now in MAVLink 2 signing's unit: 10 us since 2015-01-01 (wall clock; 0 before that date).
pub fn signing_now() -> u64 {
    let unix_us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros());
    let since = unix_us.saturating_sub(u128::from(SIGNING_EPOCH_UNIX_S) * 1_000_000) / 10;
    u64::try_from(since).unwrap_or(u64::MAX)
}

/// The largest signing timestamp: 48 bits.
pub const MAX_SIGNING_TIMESTAMP: u64 = (1 << 48) - 1;

/// Signed streams tracked per receiver (the bridge has one autopilot; a few more components
/// on the link are tolerated).
pub const MAX_STREAMS: usize = 8;

/// The last accepted signing timestamp of one stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamStamp {
    /// The link id in the sender's signatures.
    pub link_id: u8,
    /// The sender's system id.
    pub system_id: u8,
    /// The sender's component id.
    pub component_id: u8,
    /// The newest timestamp accepted from it (10 us since 2015).
    pub timestamp: u64,
}

/// The signing timestamps one end keeps across restarts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SigningState {
    /// The link id this end signs with, and the last timestamp it sent (0: none).
    pub sent: Option<(u8, u64)>,
    /// The newest timestamp accepted per stream.
    pub accepted: [Option<StreamStamp>; MAX_STREAMS],
}

/// Why a signed frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Not signed, or not signed with the key.
    Signature,
    /// Signed with the key, but not newer than its stream's last or the receiver's start.
    Replay,
}

/// The receive side of signing: checks signatures and refuses what is not newer than the
/// last accepted timestamp of its stream, or than the start (`floor`): a missing state means
/// "from now", never "from 0".
#[derive(Clone)]
pub struct Verifier {
    key: [u8; 32],
    /// Nothing stamped at or before this is accepted from any stream.
    floor: u64,
    streams: [Option<StreamStamp>; MAX_STREAMS],
}

impl std::fmt::Debug for Verifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The key stays out of logs.
        f.debug_struct("Verifier")
            .field("floor", &self.floor)
            .field("streams", &self.streams)
            .finish_non_exhaustive()
    }
}

impl Verifier {
    /// A verifier started at `start` (signing units, normally [`signing_now`]) that resumes
    /// the streams of `saved`.
    pub fn new(key: [u8; 32], start: u64, saved: &SigningState) -> Self {
        Verifier {
            key,
            floor: start,
            streams: saved.accepted,
        }
    }

    /// Checks a frame's signature and timestamp; on success its stream's timestamp advances.
    pub fn verify(&mut self, raw: &MAVLinkV2MessageRaw) -> Result<(), Refusal> {
        if raw.incompatibility_flags() & IFLAG_SIGNED == 0 {
            return Err(Refusal::Signature);
        }
        let mut sig = [0u8; 6];
        raw.calculate_signature(&self.key, &mut sig);
        if sig != raw.signature_value() {
            return Err(Refusal::Signature);
        }
        let stamp = StreamStamp {
            link_id: raw.signature_link_id(),
            // A one-byte field on the wire, widened by the crate.
            system_id: raw.system_id() as u8,
            component_id: raw.component_id(),
            timestamp: raw.signature_timestamp(),
        };
        let same = |s: &StreamStamp| {
            (s.link_id, s.system_id, s.component_id)
                == (stamp.link_id, stamp.system_id, stamp.component_id)
        };
        let slot = match self
            .streams
            .iter()
            .position(|s| s.as_ref().is_some_and(same))
        {
            Some(i) => i,
            None => match self.streams.iter().position(Option::is_none) {
                Some(i) => i,
                None => {
                    // Full: forget the stream heard from longest ago, and raise the floor to
                    // its timestamp, so that none of its old frames can pass as a new stream.
                    let (i, oldest) = self
                        .streams
                        .iter()
                        .enumerate()
                        .filter_map(|(i, s)| s.map(|s| (i, s.timestamp)))
                        .min_by_key(|&(_, t)| t)
                        .unwrap_or((0, 0));
                    self.floor = self.floor.max(oldest);
                    self.streams[i] = None;
                    i
                }
            },
        };
        let last = self.streams[slot].map_or(0, |s| s.timestamp);
        if stamp.timestamp <= last.max(self.floor) {
            return Err(Refusal::Replay);
        }
        self.streams[slot] = Some(stamp);
        Ok(())
    }

    /// The newest timestamps accepted, per stream.
    pub fn accepted(&self) -> [Option<StreamStamp>; MAX_STREAMS] {
        self.streams
    }

    /// The newest timestamp accepted from any stream (0: none).
    pub fn newest(&self) -> u64 {
        self.streams
            .iter()
            .flatten()
            .map(|s| s.timestamp)
            .max()
            .unwrap_or(0)
    }
}

/// The send side of signing: each frame's timestamp is the clock's, and always above the
/// last sent (and, after a restart, above the saved one).
#[derive(Clone)]
pub struct Signer {
    key: [u8; 32],
    link_id: u8,
    last: u64,
    clock: fn() -> u64,
}

impl std::fmt::Debug for Signer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Signer")
            .field("link_id", &self.link_id)
            .field("last", &self.last)
            .finish_non_exhaustive()
    }
}

impl Signer {
    /// A signer on `link_id` whose timestamps come from `clock` (signing units, normally
    /// [`signing_now`]) and start above `max(saved, clock())`.
    pub fn new(key: [u8; 32], link_id: u8, saved: &SigningState, clock: fn() -> u64) -> Self {
        let saved_sent = match saved.sent {
            Some((link, t)) if link == link_id => t,
            _ => 0,
        };
        Signer {
            key,
            link_id,
            last: saved_sent.max(clock()),
            clock,
        }
    }

    /// The next frame's timestamp.
    pub fn next_timestamp(&mut self) -> u64 {
        let t = self
            .last
            .saturating_add(1)
            .max((self.clock)())
            .min(MAX_SIGNING_TIMESTAMP);
        self.last = t;
        t
    }

    /// Signs a frame serialised for signing.
    fn sign(&mut self, raw: &mut MAVLinkV2MessageRaw) {
        let t = self.next_timestamp();
        *raw.signature_link_id_mut() = self.link_id;
        raw.signature_timestamp_bytes_mut()
            .copy_from_slice(&t.to_le_bytes()[..6]);
        let mut sig = [0u8; 6];
        raw.calculate_signature(&self.key, &mut sig);
        raw.signature_value_mut().copy_from_slice(&sig);
    }

    /// The link id and the last timestamp sent.
    pub fn sent(&self) -> (u8, u64) {
        (self.link_id, self.last)
    }

    /// Sends above `timestamp` from now on: the spec's rule that an end's timestamp follows
    /// the newest it accepted, so that an end whose clock lags (no RTC at boot) still stamps
    /// above what its peer has seen, and a restarted peer accepts it.
    pub fn follow(&mut self, timestamp: u64) {
        self.last = self.last.max(timestamp.min(MAX_SIGNING_TIMESTAMP));
    }
}

/// A decoded frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Sender and sequence number.
    pub header: MavHeader,
    /// Whether it carried a valid signature.
    pub signed: bool,
    /// The message.
    pub message: MavMessage,
}

/// Senders whose sequence numbers are tracked (the bridge talks to one autopilot; a few
/// more components on the same link are tolerated, beyond that gaps are not counted).
const TRACKED_SENDERS: usize = 8;

/// The receive path.
pub struct Decoder {
    buf: Box<[u8]>,
    len: usize,
    signing: Option<Verifier>,
    last_seq: [Option<(u32, u8, u8)>; TRACKED_SENDERS],
    raw: Box<MAVLinkV2MessageRaw>,
    /// What was counted so far.
    pub counters: RxCounters,
}

impl Decoder {
    /// A decoder; with a key, only frames signed with it and stamped after now are accepted
    /// (the others are refused and counted). See [`Decoder::with_verifier`] to resume saved
    /// timestamps.
    pub fn new(key: Option<[u8; 32]>) -> Self {
        Self::with_verifier(key.map(|k| Verifier::new(k, signing_now(), &SigningState::default())))
    }

    /// A decoder that checks signatures with `verifier`; `None`: no signing.
    pub fn with_verifier(verifier: Option<Verifier>) -> Self {
        Decoder {
            buf: vec![0; 4 * MAX_FRAME].into_boxed_slice(),
            len: 0,
            signing: verifier,
            last_seq: [None; TRACKED_SENDERS],
            raw: Box::new(MAVLinkV2MessageRaw::new()),
            counters: RxCounters::default(),
        }
    }

    /// The signing streams' newest accepted timestamps (`None`: no signing).
    pub fn accepted(&self) -> Option<[Option<StreamStamp>; MAX_STREAMS]> {
        self.signing.as_ref().map(Verifier::accepted)
    }

    /// The newest signing timestamp accepted from any stream (0: none, or no signing).
    pub fn newest_accepted(&self) -> u64 {
        self.signing.as_ref().map_or(0, Verifier::newest)
    }

    /// Feeds bytes from a stream (serial): a frame may be split over calls.
    pub fn push_stream(&mut self, mut bytes: &[u8], on_frame: &mut impl FnMut(Frame)) {
        while !bytes.is_empty() {
            let room = self.buf.len() - self.len;
            let n = room.min(bytes.len());
            self.buf[self.len..self.len + n].copy_from_slice(&bytes[..n]);
            self.len += n;
            bytes = &bytes[n..];
            self.scan(on_frame);
            if self.len == self.buf.len() {
                // Cannot happen: after a scan less than one frame remains. Stay safe anyway.
                self.counters.junk_bytes += self.len as u64;
                self.len = 0;
            }
        }
    }

    /// Feeds one datagram (UDP): frames never span datagrams, so what is left at its end
    /// is a truncated frame.
    pub fn push_datagram(&mut self, bytes: &[u8], on_frame: &mut impl FnMut(Frame)) {
        self.push_stream(bytes, on_frame);
        if self.len > 0 {
            if self.buf[0] == STX_V2 || self.buf[0] == STX_V1 {
                self.counters.truncated += 1;
                self.counters.junk_bytes += self.len as u64 - 1;
            } else {
                self.counters.junk_bytes += self.len as u64;
            }
            self.len = 0;
        }
    }

    /// Decodes every complete frame in the buffer and keeps the incomplete rest.
    fn scan(&mut self, on_frame: &mut impl FnMut(Frame)) {
        let mut pos = 0;
        loop {
            // Resynchronise on the next marker.
            match self.buf[pos..self.len]
                .iter()
                .position(|&b| b == STX_V2 || b == STX_V1)
            {
                Some(i) => {
                    self.counters.junk_bytes += i as u64;
                    pos += i;
                }
                None => {
                    self.counters.junk_bytes += (self.len - pos) as u64;
                    pos = self.len;
                    break;
                }
            }
            let avail = self.len - pos;
            if self.buf[pos] == STX_V1 {
                match self.scan_v1(pos, on_frame) {
                    Some(next) => {
                        pos = next;
                        continue;
                    }
                    None => break,
                }
            }
            if avail < HEADER {
                break;
            }
            let payload_len = self.buf[pos + 1] as usize;
            let flags = self.buf[pos + 2];
            let signed = flags & IFLAG_SIGNED != 0;
            let frame_len = HEADER + payload_len + 2 + if signed { SIGNATURE } else { 0 };
            if flags & !IFLAG_SIGNED != 0 {
                self.counters.bad_flags += 1;
                pos += 1;
                continue;
            }
            if avail < frame_len {
                break;
            }
            let candidate = &self.buf[pos..pos + frame_len];
            let raw = &mut *self.raw;
            raw.as_mut_slice()[..frame_len].copy_from_slice(candidate);
            let id = raw.message_id();
            if MavMessage::default_message_from_id(id).is_none() {
                // Without the dialect's extra CRC the frame cannot be checked: it may be
                // noise, so only its marker is consumed.
                self.counters.unknown_ids += 1;
                pos += 1;
                continue;
            }
            if !raw.has_valid_crc::<MavMessage>() {
                self.counters.crc_errors += 1;
                pos += 1;
                continue;
            }
            // A real frame from here on: it is consumed whole, whatever happens to it.
            pos += frame_len;
            if let Some(signing) = &mut self.signing {
                match signing.verify(raw) {
                    Ok(()) => {}
                    Err(Refusal::Signature) => {
                        self.counters.signature_failures += 1;
                        continue;
                    }
                    Err(Refusal::Replay) => {
                        self.counters.replays += 1;
                        continue;
                    }
                }
            }
            let header = MavHeader {
                sequence: raw.sequence(),
                system_id: raw.system_id(),
                component_id: raw.component_id(),
            };
            count_gap(&mut self.last_seq, &mut self.counters, &header);
            match MavMessage::parse(MavlinkVersion::V2, id, raw.payload()) {
                Ok(message) => {
                    self.counters.frames_ok += 1;
                    on_frame(Frame {
                        header,
                        signed: signed && self.signing.is_some(),
                        message,
                    });
                }
                Err(_) => self.counters.decode_errors += 1,
            }
        }
        self.buf.copy_within(pos..self.len, 0);
        self.len -= pos;
    }

    /// The MAVLink 1 candidate at `pos`: where the scan goes on (past the frame, or past
    /// its marker when it is not one), or `None` when it is not complete yet.
    fn scan_v1(&mut self, pos: usize, on_frame: &mut impl FnMut(Frame)) -> Option<usize> {
        let avail = self.len - pos;
        if avail < HEADER_V1 {
            return None;
        }
        let payload_len = self.buf[pos + 1] as usize;
        let frame_len = HEADER_V1 + payload_len + 2;
        if avail < frame_len {
            return None;
        }
        let id = u32::from(self.buf[pos + 5]);
        if MavMessage::default_message_from_id(id).is_none() {
            self.counters.unknown_ids += 1;
            return Some(pos + 1);
        }
        let mut raw = MAVLinkV1MessageRaw::new();
        raw.as_mut_slice()[..frame_len].copy_from_slice(&self.buf[pos..pos + frame_len]);
        if !raw.has_valid_crc::<MavMessage>() {
            self.counters.crc_errors += 1;
            return Some(pos + 1);
        }
        let next = pos + frame_len;
        if self.signing.is_some() {
            self.counters.v1_refused += 1;
            return Some(next);
        }
        let header = MavHeader {
            sequence: raw.sequence(),
            system_id: u32::from(raw.system_id()),
            component_id: raw.component_id(),
        };
        count_gap(&mut self.last_seq, &mut self.counters, &header);
        match MavMessage::parse(MavlinkVersion::V1, id, raw.payload()) {
            Ok(message) => {
                self.counters.frames_ok += 1;
                self.counters.v1_frames += 1;
                on_frame(Frame {
                    header,
                    signed: false,
                    message,
                });
            }
            Err(_) => self.counters.decode_errors += 1,
        }
        Some(next)
    }
}

fn count_gap(
    last_seq: &mut [Option<(u32, u8, u8)>; TRACKED_SENDERS],
    counters: &mut RxCounters,
    h: &MavHeader,
) {
    let key = (h.system_id, h.component_id);
    for slot in last_seq.iter_mut() {
        match slot {
            Some((sys, comp, last)) if (*sys, *comp) == key => {
                let gap = h.sequence.wrapping_sub(*last).wrapping_sub(1);
                // A gap of 255 is a repeat or reordering, not 255 lost frames.
                if gap != 255 {
                    counters.seq_lost += u64::from(gap);
                }
                *last = h.sequence;
                return;
            }
            None => {
                *slot = Some((key.0, key.1, h.sequence));
                return;
            }
            _ => {}
        }
    }
}

/// The send path: numbers frames and signs them when a key is given.
pub struct Encoder {
    system_id: u8,
    component_id: u8,
    sequence: u8,
    signing: Option<Signer>,
    raw: Box<MAVLinkV2MessageRaw>,
}

impl Encoder {
    /// An encoder for frames from (`system_id`, `component_id`), signed on `link_id` when a
    /// key is given, its timestamps from now on (see [`Encoder::with_signer`] to resume).
    pub fn new(system_id: u8, component_id: u8, key: Option<[u8; 32]>, link_id: u8) -> Self {
        let signer = key.map(|k| Signer::new(k, link_id, &SigningState::default(), signing_now));
        Self::with_signer(system_id, component_id, signer)
    }

    /// An encoder that signs with `signer`; `None`: unsigned.
    pub fn with_signer(system_id: u8, component_id: u8, signer: Option<Signer>) -> Self {
        Encoder {
            system_id,
            component_id,
            sequence: 0,
            signing: signer,
            raw: Box::new(MAVLinkV2MessageRaw::new()),
        }
    }

    /// The link id and the last signing timestamp sent (`None`: unsigned).
    pub fn sent(&self) -> Option<(u8, u64)> {
        self.signing.as_ref().map(Signer::sent)
    }

    /// Signs above `timestamp` from now on ([`Signer::follow`]; pass the decoder's
    /// [`Decoder::newest_accepted`]).
    pub fn follow(&mut self, timestamp: u64) {
        if let Some(s) = &mut self.signing {
            s.follow(timestamp);
        }
    }

    /// Serialises (and signs) the next frame; the slice is valid until the next call.
    pub fn encode(&mut self, message: &MavMessage) -> &[u8] {
        let header = MavHeader {
            system_id: self.system_id.into(),
            component_id: self.component_id,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let raw = &mut *self.raw;
        match &mut self.signing {
            Some(signing) => {
                raw.serialize_message_for_signing(header, message);
                signing.sign(raw);
            }
            None => raw.serialize_message(header, message),
        }
        raw.raw_bytes()
    }

    /// Serialises (and signs) `message` under another sender's `header` (a routed frame
    /// keeps its system, component and sequence number); our own sequence does not move.
    pub fn encode_as(&mut self, header: MavHeader, message: &MavMessage) -> &[u8] {
        let raw = &mut *self.raw;
        match &mut self.signing {
            Some(signing) => {
                raw.serialize_message_for_signing(header, message);
                signing.sign(raw);
            }
            None => raw.serialize_message(header, message),
        }
        raw.raw_bytes()
    }

    /// Whether frames are signed.
    pub fn signs(&self) -> bool {
        self.signing.is_some()
    }
}

/// The largest size of a SET_ACTUATOR_CONTROL_TARGET frame \[bytes\]: 10 header + 43 payload
/// + 2 CRC, and 13 more when signed. Used for the serial link's budget.
pub fn actuator_frame_bytes(signed: bool) -> usize {
    let payload = mavlink::dialects::common::SET_ACTUATOR_CONTROL_TARGET_DATA::ENCODED_LEN;
    HEADER + payload + 2 + if signed { SIGNATURE } else { 0 }
}

/// The largest size of one state update (ATTITUDE_QUATERNION + LOCAL_POSITION_NED) \[bytes\].
pub fn state_frames_bytes(signed: bool) -> usize {
    let extra = 2 + if signed { SIGNATURE } else { 0 };
    let att = mavlink::dialects::common::ATTITUDE_QUATERNION_DATA::ENCODED_LEN;
    let pos = mavlink::dialects::common::LOCAL_POSITION_NED_DATA::ENCODED_LEN;
    2 * (HEADER + extra) + att + pos
}

/// Checks that a serial link of `baud` (8N1: 10 bits a byte) carries `frames_per_s` frames of
/// `frame_bytes`, with 10 % left for heartbeats and TIMESYNC.
pub fn check_serial_budget(
    baud: u32,
    frames_per_s: f64,
    frame_bytes: usize,
    what: &str,
) -> Result<(), String> {
    let bytes_per_s = f64::from(baud) / 10.0;
    let need = frames_per_s * frame_bytes as f64;
    if need <= 0.9 * bytes_per_s {
        Ok(())
    } else {
        let max_rate = 0.9 * bytes_per_s / frame_bytes as f64;
        Err(format!(
            "{baud} baud carries {bytes_per_s:.0} B/s; {what} at {frames_per_s} Hz x {frame_bytes} B needs \
             {need:.0} B/s (+10 % for heartbeats and TIMESYNC): lower the rate to at most {:.0} Hz or raise the baud rate",
            max_rate.floor()
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, SET_ACTUATOR_CONTROL_TARGET_DATA};

    fn actuator(t: u64) -> MavMessage {
        MavMessage::SET_ACTUATOR_CONTROL_TARGET(SET_ACTUATOR_CONTROL_TARGET_DATA {
            time_usec: t,
            controls: [0.1, -0.2, 0.3, 0.4, 0.0, 0.0, 0.0, 0.0],
            group_mlx: 0,
            target_system: 1,
            target_component: 1,
        })
    }

    fn collect(d: &mut Decoder, bytes: &[u8], datagram: bool) -> Vec<Frame> {
        let mut out = Vec::new();
        if datagram {
            d.push_datagram(bytes, &mut |f| out.push(f));
        } else {
            d.push_stream(bytes, &mut |f| out.push(f));
        }
        out
    }

    #[test]
    fn frames_round_trip_through_a_stream_split_anywhere() {
        let mut e = Encoder::new(1, 191, None, 0);
        let mut bytes = Vec::new();
        for t in 0..20 {
            bytes.extend_from_slice(e.encode(&actuator(t)));
        }
        for chunk in [1, 3, 7, 55, 1000] {
            let mut d = Decoder::new(None);
            let mut got = Vec::new();
            for c in bytes.chunks(chunk) {
                got.extend(collect(&mut d, c, false));
            }
            assert_eq!(got.len(), 20, "chunk {chunk}");
            for (t, f) in got.iter().enumerate() {
                assert_eq!(f.message, actuator(t as u64));
                assert_eq!(f.header.component_id, 191);
            }
            assert_eq!(d.counters.frames_ok, 20);
            assert_eq!(
                d.counters,
                RxCounters {
                    frames_ok: 20,
                    ..Default::default()
                }
            );
        }
    }

    #[test]
    fn bad_frames_are_counted_and_good_ones_still_pass() {
        let mut e = Encoder::new(1, 1, None, 0);
        let good = e.encode(&actuator(1)).to_vec();
        let mut bad_crc = e.encode(&actuator(2)).to_vec();
        let n = bad_crc.len();
        bad_crc[n - 1] ^= 0xFF;
        let mut unknown = e.encode(&actuator(3)).to_vec();
        unknown[7] = 0xEE; // message id 0xEE.. not in the dialect
        unknown[8] = 0xEE;
        let good2 = e.encode(&actuator(4)).to_vec();
        let mut d = Decoder::new(None);
        let mut stream = Vec::new();
        stream.extend_from_slice(&[0x00, 0x13, 0x37]);
        stream.extend_from_slice(&good);
        stream.extend_from_slice(&bad_crc);
        stream.extend_from_slice(&unknown);
        stream.extend_from_slice(&good[..20]); // truncated, then a good frame
        stream.extend_from_slice(&good2);
        let got = collect(&mut d, &stream, true);
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].message, actuator(1));
        assert_eq!(got[1].message, actuator(4));
        assert!(d.counters.crc_errors >= 2, "{:?}", d.counters); // the bad CRC, the cut frame
        assert_eq!(d.counters.unknown_ids, 1);
        // Frames 2 and 3 never arrived as good frames: seq 0 then seq 3 is a gap of 2.
        assert_eq!(d.counters.seq_lost, 2);
    }

    #[test]
    fn a_datagram_cut_short_is_counted_as_truncated() {
        let mut e = Encoder::new(1, 1, None, 0);
        let good = e.encode(&actuator(1)).to_vec();
        let mut d = Decoder::new(None);
        assert!(collect(&mut d, &good[..good.len() - 3], true).is_empty());
        assert_eq!(d.counters.truncated, 1);
        assert_eq!(collect(&mut d, &good, true).len(), 1);
    }

    #[test]
    fn signing_accepts_the_key_and_refuses_others_unsigned_and_replays() {
        let key = [7u8; 32];
        // The receiver started a moment before (what is stamped at or before its start is
        // refused).
        let start = signing_now() - 1;
        let mut d =
            Decoder::with_verifier(Some(Verifier::new(key, start, &SigningState::default())));
        let mut signed = Encoder::new(1, 1, Some(key), 1);
        let mut wrong = Encoder::new(1, 1, Some([8u8; 32]), 1);
        let mut plain = Encoder::new(1, 1, None, 0);
        let f1 = signed.encode(&actuator(1)).to_vec();
        assert_eq!(f1.len(), actuator_frame_bytes(true));
        let got = collect(&mut d, &f1, true);
        assert_eq!(got.len(), 1);
        assert!(got[0].signed);
        assert!(collect(&mut d, wrong.encode(&actuator(2)), true).is_empty());
        assert!(collect(&mut d, plain.encode(&actuator(3)), true).is_empty());
        assert!(collect(&mut d, &f1, true).is_empty(), "a replay passed");
        assert_eq!(d.counters.signature_failures, 2);
        assert_eq!(d.counters.replays, 1);
        assert_eq!(collect(&mut d, signed.encode(&actuator(4)), true).len(), 1);
    }

    /// A fake signing clock for the tests below: a fixed instant, 2026 or so.
    const T0: u64 = 35_000_000_000_000;
    fn clock_t0() -> u64 {
        T0
    }
    fn clock_t0_plus_1s() -> u64 {
        T0 + 100_000
    }

    fn signed_frame(signer: Signer, system_id: u8, component_id: u8, t: u64) -> Vec<u8> {
        let mut e = Encoder::with_signer(system_id, component_id, Some(signer));
        e.encode(&actuator(t)).to_vec()
    }

    #[test]
    fn a_missing_state_starts_from_now_so_frames_stamped_before_the_start_are_refused() {
        let key = [3u8; 32];
        let none = SigningState::default();
        // Stamped at T0 (the sender's clock), received by a verifier started a second later.
        let old = signed_frame(Signer::new(key, 1, &none, clock_t0), 1, 1, 1);
        let fresh = signed_frame(Signer::new(key, 1, &none, clock_t0_plus_1s), 1, 1, 2);
        let mut d = Decoder::with_verifier(Some(Verifier::new(key, T0 + 50_000, &none)));
        assert!(collect(&mut d, &old, true).is_empty());
        assert_eq!(d.counters.replays, 1);
        assert_eq!(collect(&mut d, &fresh, true).len(), 1);
        let accepted = d.accepted().unwrap();
        assert_eq!(
            accepted[0],
            Some(StreamStamp {
                link_id: 1,
                system_id: 1,
                component_id: 1,
                timestamp: T0 + 100_001
            })
        );
    }

    #[test]
    fn saved_timestamps_refuse_after_a_restart_what_was_accepted_before_it() {
        let key = [4u8; 32];
        let none = SigningState::default();
        // A sender whose clock runs a second ahead of the receiver's: its frames are newer
        // than the receiver's start, so only the saved stream timestamp refuses them.
        let mut sender = Signer::new(key, 2, &none, clock_t0_plus_1s);
        let mut e = Encoder::with_signer(1, 191, Some(sender.clone()));
        let recorded: Vec<Vec<u8>> = (0..3).map(|t| e.encode(&actuator(t)).to_vec()).collect();
        let mut before = Decoder::with_verifier(Some(Verifier::new(key, T0, &none)));
        for f in &recorded {
            assert_eq!(collect(&mut before, f, true).len(), 1);
        }
        let saved = SigningState {
            sent: None,
            accepted: before.accepted().unwrap(),
        };
        // Restarted at T0 again (a clock that did not move, the worst case).
        let mut after = Decoder::with_verifier(Some(Verifier::new(key, T0, &saved)));
        for f in &recorded {
            assert!(collect(&mut after, f, true).is_empty(), "a replay passed");
        }
        assert_eq!(after.counters.replays, 3);
        // Without the saved state the same frames would pass: the state is what refuses them.
        let mut forgetful = Decoder::with_verifier(Some(Verifier::new(key, T0, &none)));
        assert_eq!(collect(&mut forgetful, &recorded[0], true).len(), 1);
        // The sender's next frame is newer and passes.
        let next = {
            sender.last = e.sent().unwrap().1;
            signed_frame(sender, 1, 191, 9)
        };
        assert_eq!(collect(&mut after, &next, true).len(), 1);
    }

    #[test]
    fn the_sent_timestamp_resumes_above_the_saved_one_and_the_clock() {
        let key = [5u8; 32];
        let saved = SigningState {
            sent: Some((1, T0 + 7_000_000)),
            accepted: [None; MAX_STREAMS],
        };
        let mut s = Signer::new(key, 1, &saved, clock_t0);
        assert_eq!(s.next_timestamp(), T0 + 7_000_001);
        assert_eq!(s.next_timestamp(), T0 + 7_000_002);
        // Another link id's saved timestamp is not this one's.
        let mut other = Signer::new(key, 2, &saved, clock_t0);
        assert_eq!(other.next_timestamp(), T0 + 1);
        assert_eq!(other.next_timestamp(), T0 + 2);
        // Without a saved state: from the clock, never from 0.
        let mut fresh = Signer::new(key, 1, &SigningState::default(), clock_t0_plus_1s);
        assert_eq!(fresh.next_timestamp(), T0 + 100_001);
    }

    #[test]
    fn the_sent_timestamp_follows_the_newest_accepted_from_a_peer_whose_clock_is_ahead() {
        let key = [8u8; 32];
        let none = SigningState::default();
        // Our clock lags (T0); the peer's runs a second ahead.
        let mut d = Decoder::with_verifier(Some(Verifier::new(key, T0 - 1, &none)));
        let theirs = signed_frame(Signer::new(key, 1, &none, clock_t0_plus_1s), 1, 1, 0);
        assert_eq!(collect(&mut d, &theirs, true).len(), 1);
        let mut ours = Encoder::with_signer(1, 191, Some(Signer::new(key, 1, &none, clock_t0)));
        ours.follow(d.newest_accepted());
        let f = ours.encode(&actuator(1)).to_vec();
        // A peer that restarted with its clock (T0 + 1 s) as its floor accepts it.
        let mut peer = Decoder::with_verifier(Some(Verifier::new(key, T0 + 100_000, &none)));
        assert_eq!(collect(&mut peer, &f, true).len(), 1);
        assert_eq!(ours.sent(), Some((1, T0 + 100_002)));
    }

    #[test]
    fn a_full_stream_table_forgets_the_oldest_stream_without_letting_its_frames_replay() {
        let key = [6u8; 32];
        let none = SigningState::default();
        let mut d = Decoder::with_verifier(Some(Verifier::new(key, T0 - 1, &none)));
        let mut first = Vec::new();
        for c in 0..MAX_STREAMS as u8 {
            let f = signed_frame(Signer::new(key, 1, &none, clock_t0), 1, 10 + c, 0);
            assert_eq!(collect(&mut d, &f, true).len(), 1);
            first.push(f);
        }
        // A ninth stream, stamped later, takes the oldest slot.
        let ninth = signed_frame(Signer::new(key, 1, &none, clock_t0_plus_1s), 1, 99, 0);
        assert_eq!(collect(&mut d, &ninth, true).len(), 1);
        // The forgotten stream's old frame comes back as a "new" stream: still refused.
        for f in &first {
            assert!(collect(&mut d, f, true).is_empty());
        }
        assert_eq!(d.counters.replays, MAX_STREAMS as u64);
    }

    #[test]
    fn random_bytes_never_panic_and_are_accounted_for() {
        let mut x = 0x1234_5678_9abc_def0u64;
        let mut d = Decoder::new(None);
        let mut e = Encoder::new(1, 1, None, 0);
        let mut good = 0;
        for round in 0..2000 {
            let mut bytes = Vec::new();
            for _ in 0..(round % 300) {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                // Plenty of markers, so the scanner is exercised on plausible headers.
                bytes.push(if x % 7 == 0 { STX_V2 } else { (x >> 24) as u8 });
            }
            if round % 3 == 0 {
                bytes.extend_from_slice(e.encode(&actuator(round)));
                good += 1;
            }
            let mut n = 0;
            d.push_stream(&bytes, &mut |_| n += 1);
        }
        // Noise can swallow a good frame only by overlapping it; most must pass.
        assert!(d.counters.frames_ok >= good * 9 / 10, "{:?}", d.counters);
        assert!(d.counters.junk_bytes > 0);
    }

    fn v1_frame(message: &MavMessage, sequence: u8) -> Vec<u8> {
        let mut raw = MAVLinkV1MessageRaw::new();
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence,
        };
        raw.serialize_message(header, message);
        raw.raw_bytes().to_vec()
    }

    #[test]
    fn mavlink_1_frames_pass_without_signing_and_are_refused_and_counted_with_it() {
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        let mut bytes = v1_frame(&hb, 0);
        let mut e = Encoder::new(1, 1, None, 0);
        bytes.extend_from_slice(e.encode(&actuator(1)));
        bytes.extend(v1_frame(&hb, 1));
        for chunk in [1, 5, 1000] {
            let mut d = Decoder::new(None);
            let mut got = Vec::new();
            for c in bytes.chunks(chunk) {
                got.extend(collect(&mut d, c, false));
            }
            assert_eq!(got.len(), 3, "chunk {chunk}: {:?}", d.counters);
            assert_eq!(got[0].message, hb);
            assert_eq!(
                (got[0].header.system_id, got[0].header.component_id),
                (255, 190)
            );
            assert!(!got[0].signed);
            assert_eq!(got[1].message, actuator(1));
            assert_eq!((d.counters.v1_frames, d.counters.frames_ok), (2, 3));
            assert_eq!(d.counters.junk_bytes, 0, "{:?}", d.counters);
        }
        // A bad CRC is a CRC error, as for MAVLink 2.
        let mut bad = v1_frame(&hb, 2);
        let n = bad.len();
        bad[n - 1] ^= 0xFF;
        let mut d = Decoder::new(None);
        assert!(collect(&mut d, &bad, true).is_empty());
        assert_eq!(d.counters.crc_errors, 1);
        // With signing on: refused (it cannot carry a signature) and counted.
        let mut d = Decoder::new(Some([9u8; 32]));
        assert!(collect(&mut d, &v1_frame(&hb, 3), true).is_empty());
        assert_eq!((d.counters.v1_refused, d.counters.frames_ok), (1, 0));
    }

    #[test]
    fn serial_budget_matches_the_issue_figures() {
        assert_eq!(actuator_frame_bytes(false), 55);
        assert_eq!(actuator_frame_bytes(true), 68);
        assert!(check_serial_budget(921_600, 1000.0, 68, "commands").is_ok());
        let e = check_serial_budget(57_600, 1000.0, 55, "commands").unwrap_err();
        assert!(e.contains("at most 94 Hz"), "{e}");
        let _ = HEARTBEAT_DATA::default();
    }
}
