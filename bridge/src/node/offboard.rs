//! PX4's offboard start-up, the bridge's side: PX4 switches to OFFBOARD only while set-points
//! arrive, so the bridge streams them first, then asks for OFFBOARD (MAV_CMD_DO_SET_MODE)
//! and arms (MAV_CMD_COMPONENT_ARM_DISARM), again every [`RETRY_NS`] until the autopilot's
//! HEARTBEAT says OFFBOARD and armed. The set-points stream whatever the answers: an
//! autopilot that never ACKs (or is not PX4) still gets them.
//!
//! What is safe after the autopilot left OFFBOARD on its own (its offboard-loss failsafe,
//! a ground station switching to HOLD, a reboot): PX4 leaves the decision to come back to
//! the operator, and so does the bridge by default; it asks again only with
//! `mavlink.reengage_offboard = true`. A bridge that starts and finds the autopilot armed
//! but not in OFFBOARD (a flight it did not start, or one that failed safe before the
//! bridge restarted) leaves it alone too, unless so configured. It asks only while the
//! controller's own commands are fresh, never on the bridge's hold alone.
//!
//! Pure state: time is injected, the node sends what [`OffboardStart::poll`] asks for.

use gecko_mavlink::messages;
use gecko_mavlink::px4::Px4Mode;
use gecko_runtime::ratelimit::RateLimit;
use mavlink::dialects::common::{MavCmd, MavResult, COMMAND_ACK_DATA, HEARTBEAT_DATA};

/// How often the start-up asks again \[ns\] (about 1 Hz).
pub const RETRY_NS: u64 = 1_000_000_000;

/// The controller's set-points stream this long before OFFBOARD is first asked for \[ns\].
pub const STREAM_FIRST_NS: u64 = 100_000_000;

/// Where the start-up is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Phase {
    /// No autopilot HEARTBEAT yet.
    #[default]
    Waiting,
    /// The autopilot is not PX4: no modes to ask for; the set-points stream.
    NotPx4,
    /// Asking for OFFBOARD and arming.
    Starting,
    /// The autopilot says OFFBOARD and armed.
    Engaged,
    /// The autopilot left OFFBOARD (or was found armed outside it) and is left alone.
    Left,
}

/// What the start-up did and heard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct OffboardCounters {
    /// MAV_CMD_DO_SET_MODE (OFFBOARD) sent.
    pub mode_requests: u64,
    /// MAV_CMD_COMPONENT_ARM_DISARM (arm) sent.
    pub arm_requests: u64,
    /// Their COMMAND_ACKs with MAV_RESULT_ACCEPTED.
    pub acks_accepted: u64,
    /// Their COMMAND_ACKs with another result.
    pub acks_refused: u64,
    /// Times the autopilot came to OFFBOARD and armed.
    pub engaged: u64,
    /// Times it left (or was found armed outside OFFBOARD).
    pub left: u64,
}

/// What to send now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Requests {
    /// MAV_CMD_DO_SET_MODE OFFBOARD.
    pub set_mode: bool,
    /// MAV_CMD_COMPONENT_ARM_DISARM arm (after the mode, as PX4's own tools order them).
    pub arm: bool,
}

impl Requests {
    /// The COMMAND_LONGs, in order, to (`target_system`, `target_component`).
    pub fn messages(
        &self,
        target_system: u8,
        target_component: u8,
    ) -> impl Iterator<Item = mavlink::dialects::common::MavMessage> {
        let mode = self.set_mode.then(|| {
            messages::set_mode_command(Px4Mode::OFFBOARD, target_system, target_component)
        });
        let arm = self
            .arm
            .then(|| messages::arm_command(true, target_system, target_component));
        mode.into_iter().chain(arm)
    }
}

/// The start-up's state.
#[derive(Debug, Clone)]
pub struct OffboardStart {
    reengage: bool,
    phase: Phase,
    /// The autopilot's mode and arming from its last HEARTBEAT.
    status: Option<(Px4Mode, bool)>,
    /// Since when the controller's set-points have streamed without a gap.
    streaming_since: Option<u64>,
    next_try_ns: u64,
    counters: OffboardCounters,
    ack_log: RateLimit,
}

impl OffboardStart {
    /// A start-up; `reengage`: `mavlink.reengage_offboard`.
    pub fn new(reengage: bool) -> Self {
        OffboardStart {
            reengage,
            phase: Phase::Waiting,
            status: None,
            streaming_since: None,
            next_try_ns: 0,
            counters: OffboardCounters::default(),
            ack_log: RateLimit::per_second(),
        }
    }

    /// Where it is.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// What it counted.
    pub fn counters(&self) -> OffboardCounters {
        self.counters
    }

    /// The autopilot's HEARTBEAT.
    pub fn on_heartbeat(&mut self, h: &HEARTBEAT_DATA) {
        let Some((mode, armed)) = messages::px4_status(h) else {
            if self.phase == Phase::Waiting {
                tracing::info!(
                    autopilot = ?h.autopilot,
                    "the autopilot is not PX4: no offboard start-up, set-points stream as they are"
                );
                self.phase = Phase::NotPx4;
            }
            return;
        };
        self.status = Some((mode, armed));
        let engaged = mode == Px4Mode::OFFBOARD && armed;
        let before = self.phase;
        self.phase = match (self.phase, engaged) {
            (_, true) => Phase::Engaged,
            (Phase::Waiting | Phase::NotPx4, false) if armed && !self.reengage => Phase::Left,
            (Phase::Waiting | Phase::NotPx4, false) => Phase::Starting,
            (Phase::Engaged | Phase::Left, false) if self.reengage => Phase::Starting,
            (Phase::Engaged, false) => Phase::Left,
            (p, false) => p,
        };
        if self.phase == before {
            return;
        }
        match self.phase {
            Phase::Engaged => {
                self.counters.engaged += 1;
                tracing::info!(
                    mode_requests = self.counters.mode_requests,
                    arm_requests = self.counters.arm_requests,
                    "autopilot in OFFBOARD and armed"
                );
            }
            Phase::Left => {
                self.counters.left += 1;
                tracing::error!(
                    ?mode,
                    armed,
                    "autopilot not in OFFBOARD (a failsafe, a ground station, or a flight the \
                     bridge did not start): left alone (mavlink.reengage_offboard = false)"
                );
            }
            Phase::Starting if before == Phase::Engaged => {
                self.counters.left += 1;
                tracing::warn!(
                    ?mode,
                    armed,
                    "autopilot left OFFBOARD: asking again (mavlink.reengage_offboard = true)"
                );
                // Ask at once.
                self.next_try_ns = 0;
            }
            _ => {}
        }
    }

    /// A COMMAND_ACK from the autopilot: counted and logged when it answers the start-up.
    pub fn on_ack(&mut self, a: &COMMAND_ACK_DATA, now: u64) {
        if !matches!(
            a.command,
            MavCmd::MAV_CMD_DO_SET_MODE | MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
        ) {
            return;
        }
        let accepted = a.result == MavResult::MAV_RESULT_ACCEPTED;
        if accepted {
            self.counters.acks_accepted += 1;
        } else {
            self.counters.acks_refused += 1;
        }
        if let Some(more) = self.ack_log.allow(now) {
            if accepted {
                tracing::info!(command = ?a.command, more_since_last_line = more, "autopilot accepted");
            } else {
                tracing::warn!(
                    command = ?a.command,
                    result = ?a.result,
                    more_since_last_line = more,
                    "autopilot refused; asking again in a second"
                );
            }
        }
    }

    /// What to send at `now`; `streaming`: the controller's set-points go out now.
    pub fn poll(&mut self, now: u64, streaming: bool) -> Requests {
        if !streaming {
            self.streaming_since = None;
        } else if self.streaming_since.is_none() {
            self.streaming_since = Some(now);
        }
        let streamed = self
            .streaming_since
            .is_some_and(|t| now.saturating_sub(t) >= STREAM_FIRST_NS);
        if self.phase != Phase::Starting || !streamed || now < self.next_try_ns {
            return Requests::default();
        }
        self.next_try_ns = now + RETRY_NS;
        let (mode, armed) = self.status.unwrap_or((Px4Mode::HOLD, false));
        let r = Requests {
            set_mode: mode != Px4Mode::OFFBOARD,
            arm: !armed,
        };
        self.counters.mode_requests += u64::from(r.set_mode);
        self.counters.arm_requests += u64::from(r.arm);
        tracing::info!(
            set_mode = r.set_mode,
            arm = r.arm,
            mode_requests = self.counters.mode_requests,
            arm_requests = self.counters.arm_requests,
            "offboard start-up: asking the autopilot"
        );
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::MavMessage;

    const MS: u64 = 1_000_000;

    fn heartbeat(mode: Px4Mode, armed: bool) -> HEARTBEAT_DATA {
        match messages::px4_heartbeat(mode, armed, false) {
            MavMessage::HEARTBEAT(h) => h,
            _ => unreachable!(),
        }
    }

    fn ack(command: MavCmd, result: MavResult) -> COMMAND_ACK_DATA {
        COMMAND_ACK_DATA {
            command,
            result,
            ..Default::default()
        }
    }

    /// Polls every ms from `from` to `to`, streaming; the requests and when.
    fn run(s: &mut OffboardStart, from: u64, to: u64) -> Vec<(u64, Requests)> {
        (from..=to)
            .filter_map(|ms| {
                let r = s.poll(ms * MS, true);
                (r != Requests::default()).then_some((ms, r))
            })
            .collect()
    }

    #[test]
    fn it_streams_first_then_asks_mode_and_arm_at_1_hz_until_the_heartbeat_says_so() {
        let mut s = OffboardStart::new(false);
        // Nothing before the autopilot is heard.
        assert!(run(&mut s, 0, 500).is_empty());
        s.on_heartbeat(&heartbeat(Px4Mode::HOLD, false));
        assert_eq!(s.phase(), Phase::Starting);
        // Not streaming: nothing; streaming for 100 ms first.
        assert_eq!(s.poll(501 * MS, false), Requests::default());
        let both = Requests {
            set_mode: true,
            arm: true,
        };
        let asked = run(&mut s, 1000, 3500);
        assert_eq!(asked, vec![(1100, both), (2100, both), (3100, both)]);
        // No ACK ever came; it kept asking. Now OFFBOARD but disarmed: only the arm.
        s.on_heartbeat(&heartbeat(Px4Mode::OFFBOARD, false));
        let arm = Requests {
            set_mode: false,
            arm: true,
        };
        assert_eq!(run(&mut s, 3501, 4200), vec![(4100, arm)]);
        s.on_heartbeat(&heartbeat(Px4Mode::OFFBOARD, true));
        assert_eq!(s.phase(), Phase::Engaged);
        assert!(run(&mut s, 4201, 9000).is_empty());
        let c = s.counters();
        assert_eq!((c.mode_requests, c.arm_requests, c.engaged), (3, 4, 1));
        assert_eq!(both.messages(1, 1).count() + arm.messages(1, 1).count(), 3);
    }

    #[test]
    fn acks_are_counted_by_result() {
        let mut s = OffboardStart::new(false);
        s.on_ack(
            &ack(
                MavCmd::MAV_CMD_DO_SET_MODE,
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            ),
            0,
        );
        s.on_ack(
            &ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
            MS,
        );
        s.on_ack(
            &ack(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
            2 * MS,
        );
        s.on_ack(
            &ack(
                MavCmd::MAV_CMD_REQUEST_MESSAGE,
                MavResult::MAV_RESULT_DENIED,
            ),
            3 * MS,
        );
        let c = s.counters();
        assert_eq!((c.acks_accepted, c.acks_refused), (2, 1));
    }

    #[test]
    fn after_the_autopilot_left_offboard_it_is_left_alone_unless_configured() {
        let mut s = OffboardStart::new(false);
        s.on_heartbeat(&heartbeat(Px4Mode::OFFBOARD, true));
        s.on_heartbeat(&heartbeat(Px4Mode::HOLD, true));
        assert_eq!(s.phase(), Phase::Left);
        assert!(run(&mut s, 0, 5000).is_empty());
        // Put back by someone else: followed.
        s.on_heartbeat(&heartbeat(Px4Mode::OFFBOARD, true));
        assert_eq!(s.phase(), Phase::Engaged);
        assert_eq!(s.counters().left, 1);

        let mut r = OffboardStart::new(true);
        r.on_heartbeat(&heartbeat(Px4Mode::OFFBOARD, true));
        r.on_heartbeat(&heartbeat(Px4Mode::HOLD, true));
        assert_eq!(r.phase(), Phase::Starting);
        let mode = Requests {
            set_mode: true,
            arm: false,
        };
        assert_eq!(run(&mut r, 0, 1500), vec![(100, mode), (1100, mode)]);
    }

    #[test]
    fn an_autopilot_found_armed_outside_offboard_or_not_px4_gets_no_requests() {
        let mut s = OffboardStart::new(false);
        s.on_heartbeat(&heartbeat(Px4Mode::HOLD, true));
        assert_eq!(s.phase(), Phase::Left);
        assert!(run(&mut s, 0, 3000).is_empty());
        let mut g = OffboardStart::new(false);
        let MavMessage::HEARTBEAT(generic) = messages::autopilot_heartbeat(false) else {
            unreachable!()
        };
        g.on_heartbeat(&generic);
        assert_eq!(g.phase(), Phase::NotPx4);
        assert!(run(&mut g, 0, 3000).is_empty());
        // Configured to take over: it asks.
        let mut t = OffboardStart::new(true);
        t.on_heartbeat(&heartbeat(Px4Mode::HOLD, true));
        assert_eq!(t.phase(), Phase::Starting);
    }
}
