//! Whose frames a link end believes: one configured peer, pinned to the address it speaks
//! from.
//!
//! A frame that passed CRC (and, with signing, its signature) is still only a claim: its
//! header names a system and component, and on UDP anyone can send one. [`PeerGate`] takes
//! a frame only if
//! * it names the configured peer (system id and component id),
//! * it does not name this end itself (a frame of ours reflected back: with signing it
//!   carries a valid signature, since it is ours),
//! * with signing, it carried a valid signature,
//! * on UDP, it came from the peer's address. The first frame that passes the other checks
//!   pins the address; another address is taken only once the pinned one has been silent
//!   for longer than the link-loss timeout, and every change is counted and logged.
//!
//! Everything else is refused and counted under its reason. The decisions are pure (time
//! injected, addresses given), so they are unit-tested without sockets.

use std::net::SocketAddr;

use mavlink::MavHeader;

/// Why a frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerRefusal {
    /// It names another system or component than the configured peer.
    NotThePeer,
    /// It names this end: a frame of ours, reflected back.
    OurOwn,
    /// Signing is on and the frame carried no valid signature.
    Unsigned,
    /// From another address than the pinned peer's, which is not silent.
    OtherAddress,
}

impl PeerRefusal {
    /// For logs and counters.
    pub fn name(self) -> &'static str {
        match self {
            PeerRefusal::NotThePeer => "not the configured peer",
            PeerRefusal::OurOwn => "our own identity (reflected)",
            PeerRefusal::Unsigned => "not signed",
            PeerRefusal::OtherAddress => "from another address than the peer's",
        }
    }
}

/// What [`PeerGate::judge`] decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// From the peer: take it.
    Take,
    /// From the peer, at a new address (the first, or one after the old fell silent): take
    /// it and send to this address from now on.
    TakeFromNewAddress(SocketAddr),
    /// Refused.
    Refuse(PeerRefusal),
}

/// Frames refused, by reason, and the peer's address changes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PeerCounters {
    /// [`PeerRefusal::NotThePeer`].
    pub not_the_peer: u64,
    /// [`PeerRefusal::OurOwn`].
    pub our_own: u64,
    /// [`PeerRefusal::Unsigned`].
    pub unsigned: u64,
    /// [`PeerRefusal::OtherAddress`].
    pub other_address: u64,
    /// Times the peer's address was pinned or changed (the first pin counts).
    pub address_changes: u64,
}

impl PeerCounters {
    /// All frames refused.
    pub fn refused(&self) -> u64 {
        self.not_the_peer + self.our_own + self.unsigned + self.other_address
    }
}

/// Who the peer is and who this end is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PeerIdentity {
    /// The peer's (system id, component id).
    pub peer: (u8, u8),
    /// This end's (system id, component id).
    pub own: (u8, u8),
    /// Only signed frames are taken.
    pub signed: bool,
    /// The pinned address may change after this long without a frame from it \[ns\].
    pub silence_ns: u64,
}

/// One link end's gate on incoming frames.
#[derive(Debug, Clone)]
pub struct PeerGate {
    id: PeerIdentity,
    address: Option<SocketAddr>,
    last_heard_ns: u64,
    /// What it refused and how often the address changed.
    pub counters: PeerCounters,
}

impl PeerGate {
    /// A gate with no address pinned yet.
    pub fn new(id: PeerIdentity) -> PeerGate {
        PeerGate {
            id,
            address: None,
            last_heard_ns: 0,
            counters: PeerCounters::default(),
        }
    }

    /// The peer's pinned address, if any.
    pub fn address(&self) -> Option<SocketAddr> {
        self.address
    }

    /// Judges a frame that passed CRC (`signed`: it carried a valid signature) from `from`
    /// (None on a serial or pty link, where there is no address) at `now_ns`.
    pub fn judge(
        &mut self,
        header: &MavHeader,
        signed: bool,
        from: Option<SocketAddr>,
        now_ns: u64,
    ) -> Verdict {
        let is = |(system, component): (u8, u8)| {
            header.system_id == u32::from(system) && header.component_id == component
        };
        let refusal = if is(self.id.own) {
            Some(PeerRefusal::OurOwn)
        } else if !is(self.id.peer) {
            Some(PeerRefusal::NotThePeer)
        } else if self.id.signed && !signed {
            Some(PeerRefusal::Unsigned)
        } else {
            None
        };
        if let Some(r) = refusal {
            return self.refuse(r);
        }
        let Some(from) = from else {
            self.last_heard_ns = now_ns;
            return Verdict::Take;
        };
        match self.address {
            Some(a) if a == from => {
                self.last_heard_ns = now_ns;
                Verdict::Take
            }
            Some(_) if now_ns.saturating_sub(self.last_heard_ns) <= self.id.silence_ns => {
                self.refuse(PeerRefusal::OtherAddress)
            }
            old => {
                self.counters.address_changes += 1;
                match old {
                    Some(a) => tracing::warn!(
                        old = %a,
                        new = %from,
                        silent_ms = now_ns.saturating_sub(self.last_heard_ns) / 1_000_000,
                        changes = self.counters.address_changes,
                        "peer silent past the link-loss timeout: following its new address"
                    ),
                    None => tracing::info!(address = %from, "peer address pinned"),
                }
                self.address = Some(from);
                self.last_heard_ns = now_ns;
                Verdict::TakeFromNewAddress(from)
            }
        }
    }

    fn refuse(&mut self, r: PeerRefusal) -> Verdict {
        let c = &mut self.counters;
        match r {
            PeerRefusal::NotThePeer => c.not_the_peer += 1,
            PeerRefusal::OurOwn => c.our_own += 1,
            PeerRefusal::Unsigned => c.unsigned += 1,
            PeerRefusal::OtherAddress => c.other_address += 1,
        }
        Verdict::Refuse(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn gate(signed: bool) -> PeerGate {
        PeerGate::new(PeerIdentity {
            peer: (1, 1),
            own: (1, 191),
            signed,
            silence_ns: 1500 * MS,
        })
    }

    fn header(system_id: u8, component_id: u8) -> MavHeader {
        MavHeader {
            system_id: system_id.into(),
            component_id,
            sequence: 0,
        }
    }

    fn addr(port: u16) -> Option<SocketAddr> {
        Some(SocketAddr::from(([127, 0, 0, 1], port)))
    }

    #[test]
    fn only_the_configured_peer_is_taken_never_our_own_identity() {
        let mut g = gate(false);
        let a = addr(14540);
        assert_eq!(
            g.judge(&header(2, 1), false, a, 0),
            Verdict::Refuse(PeerRefusal::NotThePeer)
        );
        assert_eq!(
            g.judge(&header(1, 191), false, a, 0),
            Verdict::Refuse(PeerRefusal::OurOwn)
        );
        assert_eq!(g.address(), None, "refused frames pin nothing");
        assert!(matches!(
            g.judge(&header(1, 1), false, a, 0),
            Verdict::TakeFromNewAddress(_)
        ));
        assert_eq!(g.judge(&header(1, 1), false, a, MS), Verdict::Take);
        assert_eq!(g.counters.not_the_peer, 1);
        assert_eq!(g.counters.our_own, 1);
        assert_eq!(g.counters.address_changes, 1);
    }

    #[test]
    fn with_signing_an_unsigned_frame_is_refused_and_our_own_signed_one_too() {
        let mut g = gate(true);
        let a = addr(14540);
        assert_eq!(
            g.judge(&header(1, 1), false, a, 0),
            Verdict::Refuse(PeerRefusal::Unsigned)
        );
        // A frame of ours reflected back carries our valid signature.
        assert_eq!(
            g.judge(&header(1, 191), true, addr(9999), 0),
            Verdict::Refuse(PeerRefusal::OurOwn)
        );
        assert!(matches!(
            g.judge(&header(1, 1), true, a, 0),
            Verdict::TakeFromNewAddress(_)
        ));
        assert_eq!(g.counters.refused(), 2);
    }

    #[test]
    fn another_address_is_followed_only_after_the_peer_fell_silent_past_the_timeout() {
        let mut g = gate(false);
        let (a, b) = (addr(14540), addr(40000));
        g.judge(&header(1, 1), false, a, 0);
        // A forged frame from b while a speaks: refused, every time.
        for k in 1..=100 {
            g.judge(&header(1, 1), false, a, k * 10 * MS);
            assert_eq!(
                g.judge(&header(1, 1), false, b, k * 10 * MS + 1),
                Verdict::Refuse(PeerRefusal::OtherAddress)
            );
        }
        assert_eq!(g.address(), a);
        // a falls silent at 1 s; at 2.5 s (exactly the timeout) b is still refused, after it
        // b is followed, counted.
        assert_eq!(
            g.judge(&header(1, 1), false, b, 2500 * MS),
            Verdict::Refuse(PeerRefusal::OtherAddress)
        );
        assert_eq!(
            g.judge(&header(1, 1), false, b, 2500 * MS + 1),
            Verdict::TakeFromNewAddress(SocketAddr::from(([127, 0, 0, 1], 40000)))
        );
        assert_eq!(g.address(), b);
        assert_eq!(g.counters.address_changes, 2);
        assert_eq!(g.counters.other_address, 101);
        // And now a is the stranger.
        assert_eq!(
            g.judge(&header(1, 1), false, a, 2501 * MS),
            Verdict::Refuse(PeerRefusal::OtherAddress)
        );
    }

    #[test]
    fn a_stream_link_has_no_address_and_checks_identity_alone() {
        let mut g = gate(false);
        assert_eq!(g.judge(&header(1, 1), false, None, 0), Verdict::Take);
        assert_eq!(
            g.judge(&header(7, 1), false, None, 0),
            Verdict::Refuse(PeerRefusal::NotThePeer)
        );
        assert_eq!(g.counters.address_changes, 0);
    }
}
