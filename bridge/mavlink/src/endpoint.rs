//! One end of gecko's offboard link as both processes hold it (the bridge and the
//! sim-autopilot): the peer gate, the decoder and the encoder, signed or not, and the file of
//! the signing timestamps. A read goes through [`Endpoint::receive`], so that the two ends
//! believe frames by the same rules: decoded (CRC, signature, replay), then judged by the
//! gate (the configured peer, from its address). The link itself stays with the process:
//! the bridge reopens a failed one, the sim-autopilot's lives as long as it does.

use crate::codec::{Decoder, Encoder, Frame, RxCounters};
use crate::peer::{PeerCounters, PeerGate, PeerIdentity, Verdict};
use crate::signing_state::Store;
use crate::transport::Link;
use crate::SigningSetup;

/// The codec, the peer gate and the signing state of one link end.
pub struct Endpoint {
    gate: PeerGate,
    decoder: Decoder,
    encoder: Encoder,
    store: Option<Store>,
}

impl Endpoint {
    /// The end `identity.own`, which believes only `identity.peer`. With `signing` it signs
    /// what it sends and takes only frames signed with the key, stamped after `start` (read
    /// with [`crate::codec::signing_now`] before the link opens) and after the timestamps
    /// saved by the last run.
    pub fn new(identity: PeerIdentity, signing: Option<&SigningSetup>, start: u64) -> Self {
        let (system, component) = identity.own;
        Endpoint {
            decoder: signing.map_or_else(|| Decoder::new(None), |s| s.decoder(start)),
            encoder: signing.map_or_else(
                || Encoder::new(system, component, None, 0),
                |s| s.encoder(system, component),
            ),
            store: signing.map(SigningSetup::store),
            gate: PeerGate::new(identity),
        }
    }

    /// One read of `link` into `buf`, stamped with `clock()` as it returns: the frames it
    /// completes that the decoder accepts and the gate takes go to `take` with that stamp,
    /// in order; the link follows a peer the gate saw move; the encoder stamps above the
    /// newest timestamp accepted (a peer ahead of this clock). `Ok(None)`: nothing to read.
    pub fn receive(
        &mut self,
        link: &mut Link,
        buf: &mut [u8],
        clock: impl FnOnce() -> u64,
        mut take: impl FnMut(Frame, u64),
    ) -> std::io::Result<Option<usize>> {
        let Some(n) = link.recv(buf)? else {
            return Ok(None);
        };
        let now = clock();
        let from = link.last_sender();
        let gate = &mut self.gate;
        let mut follow = None;
        let mut judge = |f: Frame| match gate.judge(&f.header, f.signed, from, now) {
            Verdict::Take => take(f, now),
            Verdict::TakeFromNewAddress(a) => {
                follow = Some(a);
                take(f, now);
            }
            Verdict::Refuse(_) => {}
        };
        let bytes = &buf[..n];
        if link.is_datagram() {
            self.decoder.push_datagram(bytes, &mut judge);
        } else {
            self.decoder.push_stream(bytes, &mut judge);
        }
        if let Some(a) = follow {
            link.follow(a);
        }
        self.encoder.follow(self.decoder.newest_accepted());
        Ok(Some(n))
    }

    /// The encoder, to frame what this end sends.
    pub fn encoder(&mut self) -> &mut Encoder {
        &mut self.encoder
    }

    /// What the decoder counted.
    pub fn rx_counters(&self) -> &RxCounters {
        &self.decoder.counters
    }

    /// What the peer gate refused, by reason.
    pub fn peer_counters(&self) -> PeerCounters {
        self.gate.counters
    }

    /// Hands the signing timestamps to the store's writer when they are due (signed links;
    /// it never blocks).
    pub fn tick_signing(&mut self, now_ns: u64) {
        if let Some(store) = &mut self.store {
            store.tick(now_ns, &self.decoder, &self.encoder);
        }
    }

    /// Saves the signing timestamps now (at exit); a failure is logged.
    pub fn save_signing_state(&mut self) {
        if let Some(store) = &mut self.store {
            if let Err(e) = store.save_now(&self.decoder, &self.encoder) {
                tracing::error!("{e}: the next start will not know the newest timestamps");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::messages;
    use gecko_config::LinkAddress;

    /// A bridge end bound on a free port, and an autopilot's link to it.
    fn ends() -> (Endpoint, Link, Link) {
        let probe = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = probe.local_addr().unwrap().port();
        drop(probe);
        let bridge =
            Link::open(&LinkAddress::parse(&format!("udpin:127.0.0.1:{port}")).unwrap()).unwrap();
        let autopilot =
            Link::open(&LinkAddress::parse(&format!("udpout:127.0.0.1:{port}")).unwrap()).unwrap();
        let end = Endpoint::new(
            PeerIdentity {
                peer: (1, 1),
                own: (1, crate::BRIDGE_COMPONENT_ID),
                signed: false,
                silence_ns: 1_000_000_000,
            },
            None,
            0,
        );
        (end, bridge, autopilot)
    }

    #[test]
    fn a_read_hands_on_the_peers_frames_with_their_stamp_and_counts_the_rest() {
        let (mut end, mut link, mut autopilot) = ends();
        let mut peer = Encoder::new(1, 1, None, 0);
        let mut stranger = Encoder::new(1, 7, None, 0);
        let hb = messages::autopilot_heartbeat(false);
        autopilot.send(stranger.encode(&hb)).unwrap();
        autopilot.send(peer.encode(&hb)).unwrap();
        let mut buf = [0u8; 2048];
        let mut taken = Vec::new();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        let mut reads = 0;
        while reads < 2 && std::time::Instant::now() < deadline {
            let read = end
                .receive(
                    &mut link,
                    &mut buf,
                    || 42,
                    |f, at| {
                        taken.push((f.header.component_id, at));
                    },
                )
                .unwrap();
            reads += usize::from(read.is_some());
        }
        assert_eq!(reads, 2, "both datagrams were read");
        assert_eq!(
            taken,
            [(1, 42)],
            "only the peer's frame, stamped by the clock"
        );
        assert_eq!(end.rx_counters().frames_ok, 2);
        assert_eq!(end.peer_counters().refused(), 1);
        // Nothing more to read.
        assert!(end
            .receive(&mut link, &mut buf, || 43, |_, _| panic!("a frame"))
            .unwrap()
            .is_none());
    }
}
