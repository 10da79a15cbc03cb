use super::*;

const MS: u64 = 1_000_000;

fn commands(cs: &[CommandSample]) -> Inbox<Received<CommandSample>, 8> {
    let mut inbox = Inbox::default();
    for c in cs {
        inbox.push(Received {
            payload: *c,
            ..Default::default()
        });
    }
    inbox
}

fn command(h_obst: f64, h_slip: f64, status: FilterStatus, flags: u8) -> CommandSample {
    CommandSample {
        h_obst,
        h_slip,
        slack: 0.0,
        filter_status: status as u8,
        flags,
        ..Default::default()
    }
}

fn up(ls: LinkSample) -> GcsView {
    GcsView {
        ls: LinkSample {
            link: link_state::UP,
            ..ls
        },
        command_stale: false,
        link_failed: false,
    }
}

fn texts(out: &GcsOutputs) -> Vec<String> {
    out.texts
        .as_slice()
        .iter()
        .map(|t| t.as_str().to_string())
        .collect()
}

#[test]
fn forwarding_is_limited_per_message_id() {
    let mut l = ForwardLimiter::new(10.0);
    // 1 kHz of #31 and #32 for one second: ten of each pass, the rest is counted.
    let mut passed = [0u32; 2];
    for k in 0..1000u64 {
        for (i, id) in [31u32, 32].into_iter().enumerate() {
            if l.allow(id, k * MS) {
                passed[i] += 1;
            }
        }
    }
    assert_eq!(passed, [10, 10]);
    assert_eq!(l.throttled, 2000 - 20);
    // A heartbeat at 1 Hz is under the limit: every one passes.
    assert!((0..5).all(|s| l.allow(0, 2000 * MS + s * 1000 * MS)));
}

#[test]
fn message_ids_beyond_the_table_are_not_forwarded() {
    let mut l = ForwardLimiter::new(10.0);
    for id in 0..FORWARD_IDS as u32 {
        assert!(l.allow(id, 0));
    }
    assert!(!l.allow(1000, 0));
    assert_eq!(l.throttled, 1);
}

#[test]
fn heartbeat_and_sys_status_come_once_a_second_with_the_loops_state() {
    let mut r = GcsReporter::new();
    let mut beats = Vec::new();
    let waiting = GcsView {
        ls: LinkSample::default(),
        command_stale: true,
        link_failed: false,
    };
    for k in 0..3000u64 {
        let mut out = GcsOutputs::default();
        let v = if k < 1500 {
            waiting
        } else {
            up(LinkSample::default())
        };
        r.update(k * MS, &v, &mut out);
        if let Some(s) = out.heartbeat {
            beats.push((k, s));
            assert!(out.sys_status.is_some());
        }
    }
    assert_eq!(
        beats,
        vec![
            (0, MavState::MAV_STATE_STANDBY),
            (1000, MavState::MAV_STATE_STANDBY),
            (2000, MavState::MAV_STATE_ACTIVE)
        ]
    );
}

#[test]
fn each_link_event_is_one_statustext() {
    let mut r = GcsReporter::new();
    let mut said = Vec::new();
    let mut step = |now: u64, v: GcsView| {
        let mut out = GcsOutputs::default();
        r.update(now, &v, &mut out);
        said.extend(texts(&out).into_iter().map(|t| (now / MS, t)));
    };
    let lost = LinkSample {
        link: link_state::LOST,
        link_lost_events: 1,
        ..Default::default()
    };
    step(0, up(LinkSample::default()));
    step(MS, up(LinkSample::default()));
    step(
        2000 * MS,
        GcsView {
            ls: lost,
            command_stale: false,
            link_failed: false,
        },
    );
    step(
        2001 * MS,
        GcsView {
            ls: lost,
            command_stale: false,
            link_failed: false,
        },
    );
    // The controller goes silent and comes back.
    step(
        2500 * MS,
        GcsView {
            ls: lost,
            command_stale: true,
            link_failed: false,
        },
    );
    step(
        2600 * MS,
        GcsView {
            ls: lost,
            command_stale: false,
            link_failed: false,
        },
    );
    // The heartbeat again, then a reboot of the autopilot (its clock goes back).
    step(
        3000 * MS,
        up(LinkSample {
            link_lost_events: 1,
            ..Default::default()
        }),
    );
    let jumped = LinkSample {
        link: link_state::LOST,
        link_lost_events: 2,
        autopilot_clock_jumps: 1,
        ..Default::default()
    };
    step(
        4000 * MS,
        GcsView {
            ls: jumped,
            command_stale: false,
            link_failed: false,
        },
    );
    assert_eq!(
        said,
        vec![
            (0, "autopilot link up".to_string()),
            // The first fresh command: the controller is there.
            (0, "controller commands forwarded".to_string()),
            (2000, "autopilot link lost: no heartbeat".to_string()),
            (2500, "controller stale, bridge holds".to_string()),
            (2600, "controller commands forwarded".to_string()),
            (3000, "autopilot link up".to_string()),
            (4000, "autopilot clock jumped (reboot?)".to_string()),
        ]
    );
}

#[test]
fn an_io_error_is_said_as_such() {
    let mut r = GcsReporter::new();
    let mut out = GcsOutputs::default();
    let ls = LinkSample {
        link: link_state::LOST,
        link_lost_events: 1,
        ..Default::default()
    };
    r.update(
        0,
        &GcsView {
            ls,
            command_stale: true,
            link_failed: true,
        },
        &mut out,
    );
    assert_eq!(texts(&out), ["autopilot link I/O error, reopening"]);
    assert_eq!(
        out.texts.as_slice()[0].severity,
        MavSeverity::MAV_SEVERITY_CRITICAL
    );
}

#[test]
fn a_flickering_filter_is_said_once_a_second_with_what_was_held_back() {
    let mut r = GcsReporter::new();
    let ok = command(0.1, 2.0, FilterStatus::Active, 0);
    let bad = command(0.004, 1.5, FilterStatus::SlackUsed, 0);
    let mut said = Vec::new();
    // The filter needs its slack every other tick for 1.5 s.
    for k in 0..1500u64 {
        let mut out = GcsOutputs::default();
        let c = if k % 2 == 0 { ok } else { bad };
        r.observe(k * MS, &commands(&[c]), &mut out);
        said.extend(texts(&out).into_iter().map(|t| (k, t)));
    }
    assert_eq!(
        said,
        vec![
            (1, "filter slack h_obst=0.004 h_slip=1.50".to_string()),
            (2, "filter conditions hold again".to_string()),
            (
                1001,
                "filter slack h_obst=0.004 h_slip=1.50 (+499)".to_string()
            ),
            (1002, "filter conditions hold again (+499)".to_string()),
        ]
    );
    assert_eq!(r.filter_events, 750);
    // Every tick after the first is an event; four were said.
    assert_eq!(r.texts_suppressed, 1499 - 4);
}

#[test]
fn the_controllers_failsafe_is_said_and_counted_in_sys_status() {
    let mut r = GcsReporter::new();
    let mut out = GcsOutputs::default();
    let hold = command(0.1, 2.0, FilterStatus::Nominal, command_flags::FAILSAFE);
    r.observe(0, &commands(&[hold, hold]), &mut out);
    r.update(0, &up(LinkSample::default()), &mut out);
    assert_eq!(
        texts(&out),
        [
            "controller failsafe, it holds",
            "autopilot link up",
            "controller commands forwarded"
        ]
    );
    assert_eq!(out.heartbeat, Some(MavState::MAV_STATE_CRITICAL));
    assert_eq!(out.sys_status.unwrap().errors_count, [0, 0, 1, 0]);
}

#[test]
fn named_values_are_the_windows_minimum_at_5_hz() {
    let mut r = GcsReporter::new();
    let mut sent = Vec::new();
    for k in 0..1000u64 {
        let mut out = GcsOutputs::default();
        // h_obst dips to 0.02 at 300 ms; the QP uses its slack at 600 ms.
        let h = if k == 300 { 0.02 } else { 0.5 };
        let status = if k == 600 {
            FilterStatus::SlackUsed
        } else {
            FilterStatus::Active
        };
        r.observe(k * MS, &commands(&[command(h, 3.0, status, 0)]), &mut out);
        r.update(k * MS, &up(LinkSample::default()), &mut out);
        for v in out.values.as_slice() {
            sent.push((k, v.name, v.value, v.time_boot_ms));
        }
    }
    // At 0, 200, ..., 800 ms, of the commands since the one before.
    let h_obst: Vec<_> = sent
        .iter()
        .filter(|s| s.1 == "h_obst_min")
        .map(|s| (s.0, s.2))
        .collect();
    assert_eq!(
        h_obst,
        vec![(0, 0.5), (200, 0.5), (400, 0.02), (600, 0.5), (800, 0.5)]
    );
    let status: Vec<_> = sent
        .iter()
        .filter(|s| s.1 == "qp_status")
        .map(|s| s.2)
        .collect();
    // The newest status of each window: only the window that ends at 600 ms saw it last.
    assert_eq!(status, vec![1.0, 1.0, 1.0, 2.0, 1.0]);
    assert!(sent.iter().all(|s| s.3 as u64 == s.0));
    assert!(sent.iter().any(|s| s.1 == "h_slip_min" && s.2 == 3.0));
}

#[test]
fn no_commands_no_values() {
    let mut r = GcsReporter::new();
    let mut out = GcsOutputs::default();
    r.update(0, &up(LinkSample::default()), &mut out);
    assert!(out.values.is_empty());
}
