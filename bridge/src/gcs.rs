//! The bridge's ground-station side, its decisions (the I/O is `gcs_link.rs`): what of the
//! autopilot's telemetry is forwarded ([`ForwardLimiter`], per message id at
//! `mavlink.gcs_rate_hz`), and what the bridge says of itself as the vehicle's onboard
//! controller, component 191 ([`GcsReporter`]): HEARTBEAT and SYS_STATUS at 1 Hz, a
//! STATUSTEXT for each failsafe, link and filter event (at most one a second per kind of
//! event), and NAMED_VALUE_FLOAT of the controller's h_obst, h_slip and QP status at 5 Hz.
//!
//! Everything here is fixed-size and takes the time as a parameter: no allocation, no clock.

use std::io::Write as _;

use gecko_control::FilterStatus;
use gecko_msgs::{command_flags, link_state, CommandSample, LinkSample};
use gecko_runtime::executor::Inbox;
use gecko_runtime::ratelimit::RateLimit;
use gecko_runtime::Received;
use mavlink::dialects::common::{MavSeverity, MavState};

/// The period of the bridge's HEARTBEAT and SYS_STATUS to the ground stations \[ns\].
pub const GCS_STATUS_PERIOD_NS: u64 = 1_000_000_000;
/// The period of the NAMED_VALUE_FLOAT values \[ns\] (5 Hz: a ground station plots them).
pub const GCS_VALUES_PERIOD_NS: u64 = 200_000_000;
/// The STATUSTEXTs one update can send (more events in one update are dropped and counted).
pub const GCS_TEXTS_PER_UPDATE: usize = 4;
/// The most message ids whose rate is limited; frames of further ids are not forwarded.
pub const FORWARD_IDS: usize = 32;

/// Limits the autopilot frames forwarded to the ground stations to a rate per message id:
/// the autopilot's 1 kHz state would flood a ground station (MAVProxy cannot keep up with
/// 2,000 frames a second; QGroundControl's displays update at a few Hz).
#[derive(Debug, Clone)]
pub struct ForwardLimiter {
    period_ns: u64,
    /// (message id, when its next frame may go \[ns\]).
    slots: [(u32, u64); FORWARD_IDS],
    len: usize,
    /// Frames held back.
    pub throttled: u64,
}

impl ForwardLimiter {
    /// At most `rate_hz` frames a second of each message id.
    pub fn new(rate_hz: f64) -> Self {
        ForwardLimiter {
            period_ns: (1e9 / rate_hz) as u64,
            slots: [(0, 0); FORWARD_IDS],
            len: 0,
            throttled: 0,
        }
    }

    /// Whether frame `f`, read at `now`, is forwarded ([`ForwardLimiter::allow`] of its id).
    pub fn allow_frame(&mut self, f: &gecko_mavlink::codec::Frame, now: u64) -> bool {
        use mavlink::Message;
        self.allow(f.message.message_id(), now)
    }

    /// A frame of message `id` at `now`: whether it is forwarded (else counted as throttled).
    /// The first frame of an id goes at once, the next one a period later.
    pub fn allow(&mut self, id: u32, now: u64) -> bool {
        let slot = match self.slots[..self.len].iter().position(|s| s.0 == id) {
            Some(i) => i,
            None if self.len < FORWARD_IDS => {
                self.slots[self.len] = (id, 0);
                self.len += 1;
                self.len - 1
            }
            None => {
                self.throttled += 1;
                return false;
            }
        };
        let next = &mut self.slots[slot].1;
        if now < *next {
            self.throttled += 1;
            return false;
        }
        *next = now + self.period_ns;
        true
    }
}

/// One STATUSTEXT: its severity and up to 50 bytes of text, NUL-padded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StatusText {
    /// The severity.
    pub severity: MavSeverity,
    /// The text.
    pub text: [u8; 50],
}

impl Default for StatusText {
    fn default() -> Self {
        StatusText {
            severity: MavSeverity::MAV_SEVERITY_INFO,
            text: [0; 50],
        }
    }
}

impl StatusText {
    /// The text up to its first NUL.
    pub fn as_str(&self) -> &str {
        let n = self.text.iter().position(|&b| b == 0).unwrap_or(50);
        std::str::from_utf8(&self.text[..n]).unwrap_or("")
    }
}

/// One NAMED_VALUE_FLOAT.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NamedValue {
    /// The name (at most 10 bytes).
    pub name: &'static str,
    /// The value.
    pub value: f32,
    /// The bridge's time since its start \[ms\].
    pub time_boot_ms: u32,
}

/// SYS_STATUS's figures the node knows; the ports add the link's (frames lost, errors).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SysStatus {
    /// errors_count1..4: command-stale events, link-lost events, controller failsafe
    /// events, filter events (saturating at 65535).
    pub errors_count: [u16; 4],
}

/// What one update asks the ground-station links to send as the bridge.
#[derive(Debug, Clone, Default)]
pub struct GcsOutputs {
    /// HEARTBEAT with this system status.
    pub heartbeat: Option<MavState>,
    /// SYS_STATUS.
    pub sys_status: Option<SysStatus>,
    /// STATUSTEXTs, oldest first.
    pub texts: Inbox<StatusText, GCS_TEXTS_PER_UPDATE>,
    /// NAMED_VALUE_FLOATs.
    pub values: Inbox<NamedValue, 4>,
}

/// What the node knows this update, for the reporter to tell the events from.
#[derive(Debug, Clone, Copy)]
pub struct GcsView {
    /// The node's link figures.
    pub ls: LinkSample,
    /// The controller's command is stale (the bridge sends its hold).
    pub command_stale: bool,
    /// The link failed with an I/O error this update.
    pub link_failed: bool,
}

/// The kinds of event a STATUSTEXT reports; each at most once a second.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Event {
    LinkUp,
    LinkLost,
    LinkIo,
    ClockJump,
    CommandStale,
    CommandFresh,
    ControllerFailsafe,
    ControllerOk,
    Filter,
    FilterOk,
}

const EVENTS: usize = 10;

/// The controller's figures over one NAMED_VALUE_FLOAT period.
#[derive(Debug, Clone, Copy)]
struct Window {
    h_obst_min: f64,
    h_slip_min: f64,
    slack_max: f64,
    status: u8,
    commands: u64,
}

impl Default for Window {
    fn default() -> Self {
        Window {
            h_obst_min: f64::INFINITY,
            h_slip_min: f64::INFINITY,
            slack_max: 0.0,
            status: 0,
            commands: 0,
        }
    }
}

/// Whether a filter status byte means the barrier conditions could not all be kept as asked
/// (a byte that is no status counts as trouble).
fn filter_trouble(status: u8) -> bool {
    FilterStatus::try_from(status).map_or(true, FilterStatus::is_trouble)
}

fn filter_name(status: u8) -> &'static str {
    FilterStatus::try_from(status).map_or("unknown", FilterStatus::name)
}

/// The bridge's own messages to the ground stations, from what the node sees.
#[derive(Debug)]
pub struct GcsReporter {
    start_ns: Option<u64>,
    next_status_ns: u64,
    next_values_ns: u64,
    prev_link: u8,
    prev_link_lost: u64,
    prev_clock_jumps: u64,
    prev_stale: bool,
    failsafe: bool,
    trouble: bool,
    failsafe_events: u64,
    filter_events: u64,
    window: Window,
    /// The newest command seen, for an event's text.
    newest: CommandSample,
    limits: [RateLimit; EVENTS],
    /// STATUSTEXTs held back by the per-event limit or by a full update.
    pub texts_suppressed: u64,
    /// STATUSTEXTs sent.
    pub texts_sent: u64,
}

impl Default for GcsReporter {
    fn default() -> Self {
        GcsReporter {
            start_ns: None,
            next_status_ns: 0,
            next_values_ns: 0,
            prev_link: link_state::WAITING,
            prev_link_lost: 0,
            prev_clock_jumps: 0,
            // No command at start: stale, but not an event (as in the node).
            prev_stale: true,
            failsafe: false,
            trouble: false,
            failsafe_events: 0,
            filter_events: 0,
            window: Window::default(),
            newest: CommandSample::default(),
            limits: std::array::from_fn(|_| RateLimit::per_second()),
            texts_suppressed: 0,
            texts_sent: 0,
        }
    }
}

impl GcsReporter {
    /// A reporter; its clocks start at the first update.
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes the controller's commands of this update (before the node takes them): the
    /// window's figures and the controller's failsafe and filter events.
    pub fn observe<const N: usize>(
        &mut self,
        now: u64,
        commands: &Inbox<Received<CommandSample>, N>,
        out: &mut GcsOutputs,
    ) {
        for r in commands.as_slice() {
            let c = r.payload;
            let w = &mut self.window;
            if c.h_obst.is_finite() {
                w.h_obst_min = w.h_obst_min.min(c.h_obst);
            }
            if c.h_slip.is_finite() {
                w.h_slip_min = w.h_slip_min.min(c.h_slip);
            }
            if c.slack.is_finite() {
                w.slack_max = w.slack_max.max(c.slack);
            }
            w.status = c.filter_status;
            w.commands += 1;
            self.newest = c;
            let failsafe = c.flags & command_flags::FAILSAFE != 0;
            if failsafe != self.failsafe {
                self.failsafe = failsafe;
                if failsafe {
                    self.failsafe_events += 1;
                    self.say(
                        now,
                        Event::ControllerFailsafe,
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        format_args!("controller failsafe, it holds"),
                        out,
                    );
                } else {
                    self.say(
                        now,
                        Event::ControllerOk,
                        MavSeverity::MAV_SEVERITY_NOTICE,
                        format_args!("controller out of failsafe"),
                        out,
                    );
                }
            }
            let trouble = filter_trouble(c.filter_status);
            if trouble != self.trouble {
                self.trouble = trouble;
                if trouble {
                    self.filter_events += 1;
                    self.say(
                        now,
                        Event::Filter,
                        MavSeverity::MAV_SEVERITY_WARNING,
                        format_args!(
                            "filter {} h_obst={:.3} h_slip={:.2}",
                            filter_name(c.filter_status),
                            c.h_obst,
                            c.h_slip
                        ),
                        out,
                    );
                } else {
                    self.say(
                        now,
                        Event::FilterOk,
                        MavSeverity::MAV_SEVERITY_INFO,
                        format_args!("filter conditions hold again"),
                        out,
                    );
                }
            }
        }
    }

    /// The link and command events of this update, and the periodic messages.
    pub fn update(&mut self, now: u64, v: &GcsView, out: &mut GcsOutputs) {
        let start = *self.start_ns.get_or_insert(now);
        let ls = &v.ls;
        let jumped = ls.autopilot_clock_jumps > self.prev_clock_jumps;
        if ls.link != self.prev_link && ls.link == link_state::UP {
            self.say(
                now,
                Event::LinkUp,
                MavSeverity::MAV_SEVERITY_INFO,
                format_args!("autopilot link up"),
                out,
            );
        } else if jumped {
            self.say(
                now,
                Event::ClockJump,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                format_args!("autopilot clock jumped (reboot?)"),
                out,
            );
        } else if v.link_failed {
            self.say(
                now,
                Event::LinkIo,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                format_args!("autopilot link I/O error, reopening"),
                out,
            );
        } else if ls.link_lost_events > self.prev_link_lost {
            self.say(
                now,
                Event::LinkLost,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                format_args!("autopilot link lost: no heartbeat"),
                out,
            );
        }
        self.prev_link = ls.link;
        self.prev_link_lost = ls.link_lost_events;
        self.prev_clock_jumps = ls.autopilot_clock_jumps;
        if v.command_stale != self.prev_stale {
            self.prev_stale = v.command_stale;
            if v.command_stale {
                self.say(
                    now,
                    Event::CommandStale,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format_args!("controller stale, bridge holds"),
                    out,
                );
            } else {
                self.say(
                    now,
                    Event::CommandFresh,
                    MavSeverity::MAV_SEVERITY_NOTICE,
                    format_args!("controller commands forwarded"),
                    out,
                );
            }
        }
        if now >= self.next_status_ns {
            self.next_status_ns = now + GCS_STATUS_PERIOD_NS;
            let status = if ls.link == link_state::WAITING {
                MavState::MAV_STATE_STANDBY
            } else if ls.link == link_state::LOST || v.command_stale || self.failsafe {
                MavState::MAV_STATE_CRITICAL
            } else {
                MavState::MAV_STATE_ACTIVE
            };
            out.heartbeat = Some(status);
            let sat = |n: u64| u16::try_from(n).unwrap_or(u16::MAX);
            out.sys_status = Some(SysStatus {
                errors_count: [
                    sat(ls.command_stale_events),
                    sat(ls.link_lost_events),
                    sat(self.failsafe_events),
                    sat(self.filter_events),
                ],
            });
        }
        if now >= self.next_values_ns {
            self.next_values_ns = now + GCS_VALUES_PERIOD_NS;
            let w = std::mem::take(&mut self.window);
            if w.commands > 0 {
                let time_boot_ms = ((now - start) / 1_000_000) as u32;
                for (name, value) in [
                    ("h_obst_min", w.h_obst_min),
                    ("h_slip_min", w.h_slip_min),
                    ("qp_status", f64::from(w.status)),
                    ("qp_slack", w.slack_max),
                ] {
                    // (A value beyond f32, as "no obstacle" may be, is left out too.)
                    let value = value as f32;
                    if value.is_finite() {
                        out.values.push(NamedValue {
                            name,
                            value,
                            time_boot_ms,
                        });
                    }
                }
            }
        }
    }

    /// A STATUSTEXT for `event`, unless one went out for it within the second (then it is
    /// counted, and the next one says how many were held back) or the update is full.
    fn say(
        &mut self,
        now: u64,
        event: Event,
        severity: MavSeverity,
        text: std::fmt::Arguments<'_>,
        out: &mut GcsOutputs,
    ) {
        let Some(held) = self.limits[event as usize].allow(now) else {
            self.texts_suppressed += 1;
            return;
        };
        if out.texts.len() == GCS_TEXTS_PER_UPDATE {
            self.texts_suppressed += 1;
            return;
        }
        let mut t = StatusText {
            severity,
            text: [0; 50],
        };
        let mut w: &mut [u8] = &mut t.text;
        // A text longer than 50 bytes is cut (write_fmt fails on the full buffer).
        let _ = w.write_fmt(text);
        if held > 0 {
            let _ = write!(w, " (+{held})");
        }
        out.texts.push(t);
        self.texts_sent += 1;
    }
}

#[cfg(test)]
mod tests;
