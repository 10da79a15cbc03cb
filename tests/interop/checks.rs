//! What tests/mavlink_interop.rs checks of one link run: the commands pymavlink decoded, the
//! states the bridge republished, a clean link, a refused peer.

use serde_json::Value;

use super::*;

pub(crate) fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Every #139 the peer decoded carries a published command (or is one of the bridge's own
/// holds, which it counts): controls, time_usec, targets; in order; at a plausible rate.
pub(crate) fn check_commands(s: &Setup, o: &Outcome) {
    let frames = o.report["actuator"].as_array().unwrap();
    let n_cmd = o.command_state_seq.len() as u64;
    // Commands sorted by their normalised thrust, to find the one a frame carries.
    let mut by_thrust: Vec<(f64, u64)> = (1..=n_cmd)
        .map(|k| (expected_controls(k, &s.limits)[3], k))
        .collect();
    by_thrust.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut matched = Vec::new();
    let mut unmatched = 0u64;
    for f in frames {
        assert_eq!(f["group_mlx"], 0, "{f}");
        assert_eq!(f["target_system"], 1, "{f}");
        assert_eq!(f["target_component"], 1, "{f}");
        assert_eq!(f["src_system"], 1, "{f}");
        assert_eq!(f["src_component"], 191, "{f}");
        let c: Vec<f64> = f["controls"].as_array().unwrap().iter().map(num).collect();
        assert_eq!(c.len(), 8, "{f}");
        assert!(
            c[4..].iter().all(|&v| v == 0.0),
            "controls 4..8 not zero: {f}"
        );
        let i = by_thrust.partition_point(|&(t, _)| t < c[3] - CONTROL_TOL);
        let hit = by_thrust[i..]
            .iter()
            .take_while(|&&(t, _)| t <= c[3] + CONTROL_TOL)
            .map(|&(_, k)| k)
            .find(|&k| {
                let e = expected_controls(k, &s.limits);
                (0..4).all(|j| (c[j] - e[j]).abs() <= CONTROL_TOL)
            });
        let Some(k) = hit else {
            unmatched += 1;
            continue;
        };
        // time_usec: the autopilot time of the state the command answered.
        let state_seq = o.command_state_seq[(k - 1) as usize];
        let expect_usec = if state_seq == 0 {
            0
        } else {
            let t = o.state_time[&state_seq];
            (t * 1000.0).round() as u64 * 1000
        };
        assert_eq!(
            f["time_usec"].as_u64().unwrap(),
            expect_usec,
            "command {k} answered state {state_seq}: {f}"
        );
        matched.push(k);
    }
    let distinct = {
        let mut d = matched.clone();
        d.dedup();
        d.len()
    };
    eprintln!(
        "{}: {} #139 frames, {} carry one of {n_cmd} commands ({distinct} distinct), {unmatched} \
         others; bridge: {} sent, {} holds",
        s.name,
        frames.len(),
        matched.len(),
        o.link.commands_sent,
        o.link.hold_sent
    );
    assert!(
        unmatched <= o.link.hold_sent,
        "{unmatched} frames carry no published command, but the bridge sent only {} holds",
        o.link.hold_sent
    );
    assert!(
        matched.windows(2).all(|w| w[0] <= w[1]),
        "frames went back to older commands"
    );
    // 1 kHz for PEER_SECONDS, less start-up; a loaded machine may lose much of it.
    let nominal = 1000.0 * PEER_SECONDS;
    assert!(
        matched.len() as f64 >= 0.25 * nominal && distinct as f64 >= 0.1 * nominal,
        "{} frames carried commands ({distinct} distinct), expected about {nominal}",
        matched.len()
    );
    assert!(o.link.commands_sent >= frames.len() as u64);
    assert_eq!(o.link.clamped, 0, "the commands are inside the limits");
}

/// Every state the bridge republished is the wall state the peer sent with its time_boot_ms,
/// within f32 precision; none is lost, none repeated.
pub(crate) fn check_states(s: &Setup, o: &Outcome) {
    let states = wall_states();
    let sent = o.report["sent"]["state_pairs"].as_u64().unwrap();
    assert!(
        sent as f64 >= 0.5 * PEER_SECONDS * 1000.0 / PERIOD_MS as f64,
        "{sent}"
    );
    let mut seen = Vec::new();
    for (i, x) in o.states.iter().enumerate() {
        assert_eq!(x.seq, i as u64 + 1, "state seqs not consecutive");
        let ms = (x.sim_time_s * 1000.0).round() as u64;
        assert!(
            (x.sim_time_s * 1000.0 - ms as f64).abs() < 1e-6
                && ms >= ORIGIN_MS
                && (ms - ORIGIN_MS).is_multiple_of(PERIOD_MS),
            "sim_time_s {} is no time_boot_ms the peer sent",
            x.sim_time_s
        );
        let k = (ms - ORIGIN_MS) / PERIOD_MS;
        assert!(k < sent, "state pair {k} was never sent ({sent} were)");
        let want = states[(k as usize) % states.len()];
        let got = [
            x.y,
            x.z,
            x.y_dot,
            x.z_dot,
            x.beta,
            x.gamma,
            x.beta_dot,
            x.gamma_dot,
        ];
        for j in 0..8 {
            assert!(
                (got[j] - want[j]).abs() <= STATE_TOL,
                "{}: state pair {k} {}: bridge {} peer sent {} (azimuth {} deg)",
                s.name,
                STATE_FIELDS[j],
                got[j],
                want[j],
                s.azimuth_deg
            );
        }
        seen.push(k);
    }
    assert!(
        seen.windows(2).all(|w| w[0] < w[1]),
        "states repeated or reordered"
    );
    eprintln!(
        "{}: the peer sent {sent} state pairs, the bridge republished {}",
        s.name,
        o.states.len()
    );
    assert_eq!(o.link.states_published, o.states.len() as u64);
    assert!(
        o.states.len() as u64 >= sent * 95 / 100,
        "only {} of {sent} states republished:\n{}",
        o.states.len(),
        o.bridge_log
    );
    assert_eq!(o.link.rejected, 0);
}

/// The link's figures of a peer the bridge accepts: every frame good, TIMESYNC both ways.
pub(crate) fn check_clean_link(o: &Outcome) {
    let l = &o.link;
    let sent = o.report["sent"]["frames"].as_u64().unwrap();
    assert_eq!(l.signature_failures, 0, "{l:?}");
    assert_eq!(l.replays, 0, "{l:?}");
    assert_eq!(l.crc_errors, 0, "{l:?}");
    assert_eq!(l.unknown_ids, 0, "{l:?}");
    assert_eq!(
        l.seq_lost, 0,
        "pymavlink's sequence numbers have gaps: {l:?}"
    );
    assert!(
        l.frames_ok >= sent * 95 / 100 && l.frames_ok <= sent,
        "the peer sent {sent} frames, the bridge took {}",
        l.frames_ok
    );
    assert_eq!(l.link, link_state::UP, "{l:?}");
    // The bridge's TIMESYNC requests reached pymavlink with their targets, and the answers
    // came back.
    let req = o.report["timesync_requests"].as_array().unwrap();
    assert!(!req.is_empty(), "no TIMESYNC request reached the peer");
    for r in req {
        assert_eq!(r["target_system"], 1, "{r}");
        assert_eq!(r["target_component"], 1, "{r}");
        assert_eq!(r["src_component"], 191, "{r}");
    }
    assert!(
        l.timesync_rtt_ns > 0 && l.timesync_rtt_ns < 500_000_000,
        "TIMESYNC round trip {} ns",
        l.timesync_rtt_ns
    );
}

/// A peer the bridge must refuse: nothing it sent passed, nothing was republished, every
/// frame counted as a signature failure.
pub(crate) fn check_refused(o: &Outcome) {
    let l = &o.link;
    let sent = o.report["sent"]["frames"].as_u64().unwrap();
    assert!(sent > 0);
    assert!(o.states.is_empty(), "{} states republished", o.states.len());
    assert_eq!(l.states_published, 0, "{l:?}");
    assert_eq!(l.frames_ok, 0, "{l:?}");
    assert_eq!(l.link, link_state::WAITING, "{l:?}");
    assert!(
        l.signature_failures >= sent * 95 / 100 && l.signature_failures <= sent,
        "the peer sent {sent} frames, the bridge counted {} signature failures",
        l.signature_failures
    );
}

pub(crate) fn actuator_frames(o: &Outcome) -> &Vec<Value> {
    let f = o.report["actuator"].as_array().unwrap();
    assert!(!f.is_empty(), "the peer decoded no #139");
    f
}

/// Every #82 the peer decoded: type_mask ATTITUDE_IGNORE only (128), the identity q, the
/// targets, time_boot_ms of the state the command answered, thrust normalised as #139's, and
/// body rates in rad/s about forward, right, down: the measured rate of the bridge's newest
/// state (the answered one, or a newer one that came first) carried forward by
/// the command's torque over the horizon ([`gecko_bridge::rates`]). No #139 in this mode.
pub(crate) fn check_rate_commands(s: &Setup, o: &Outcome) {
    // How many state periods newer than the answered state the bridge's newest may be: a
    // repeat slot (no new command yet) carries the newest command from the newest state.
    const STATE_LEAD: usize = 40;
    assert_eq!(o.report["actuator"].as_array().map(Vec::len), Some(0));
    let frames = o.report["attitude_target"].as_array().unwrap();
    let m = s.scenario.mavlink.as_ref().unwrap();
    let inertia = s.scenario.controller.model.inertia_kg_m2;
    let states = wall_states();
    let n_cmd = o.command_state_seq.len() as u64;
    let thrust_of = |k: u64| command(k).0 / s.limits.thrust_max_n;
    let mut by_thrust: Vec<(f64, u64)> = (1..=n_cmd).map(|k| (thrust_of(k), k)).collect();
    by_thrust.sort_by(|a, b| a.0.total_cmp(&b.0));
    let expected = |k: u64, state: usize| {
        let x = states[state % states.len()];
        let (beta_dot, gamma, gamma_dot) = (x[6], x[5], x[7]);
        let omega = gecko_control::model::body_rate(beta_dot, gamma, gamma_dot);
        let sp = gecko_bridge::rates::rate_setpoint_per_axis(
            inertia,
            omega.into(),
            command(k).1,
            m.rate_horizon_s,
        );
        gecko_mavlink::frames::rates_to_frd(sp)
    };
    let (mut matched, mut of_answered, mut unmatched) = (0u64, 0u64, 0u64);
    for f in frames {
        assert_eq!(
            f["type_mask"], 128,
            "attitude must be ignored, rates and thrust used: {f}"
        );
        let q: Vec<f64> = f["q"].as_array().unwrap().iter().map(num).collect();
        assert_eq!(q, [1.0, 0.0, 0.0, 0.0], "{f}");
        let thrust_body: Vec<f64> = f["thrust_body"]
            .as_array()
            .unwrap()
            .iter()
            .map(num)
            .collect();
        assert_eq!(thrust_body, [0.0; 3], "{f}");
        assert_eq!(
            (&f["target_system"], &f["target_component"]),
            (&1.into(), &1.into()),
            "{f}"
        );
        assert_eq!(
            (&f["src_system"], &f["src_component"]),
            (&1.into(), &191.into()),
            "{f}"
        );
        let thrust = num(&f["thrust"]);
        assert!((0.0..=1.0).contains(&thrust), "{f}");
        let rates: Vec<f64> = f["body_rates"]
            .as_array()
            .unwrap()
            .iter()
            .map(num)
            .collect();
        let i = by_thrust.partition_point(|&(t, _)| t < thrust - CONTROL_TOL);
        let candidates = by_thrust[i..]
            .iter()
            .take_while(|&&(t, _)| t <= thrust + CONTROL_TOL)
            .map(|&(_, k)| k);
        let boot_ms = f["time_boot_ms"].as_u64().unwrap();
        let answered = (boot_ms.saturating_sub(ORIGIN_MS) / PERIOD_MS) as usize;
        let close =
            |e: [f64; 3]| (0..3).all(|j| (rates[j] - e[j]).abs() <= 1e-5 * e[j].abs().max(1.0));
        let mut hit = None;
        for k in candidates {
            let state_seq = o.command_state_seq[(k - 1) as usize];
            if state_seq == 0 {
                // Published before the test saw a state: it names none (0), and the bridge
                // carried it from whichever state it had.
                if boot_ms == 0 && (0..states.len()).any(|x| close(expected(k, x))) {
                    hit = Some(false);
                }
                continue;
            }
            let t_ms = (o.state_time[&state_seq] * 1000.0).round() as u64;
            if t_ms != boot_ms {
                continue;
            }
            if close(expected(k, answered)) {
                hit = Some(true);
            } else if (1..=STATE_LEAD).any(|d| close(expected(k, answered + d))) {
                // A newer state reached the bridge before the command (a loaded machine).
                hit = Some(false);
            }
        }
        match hit {
            Some(a) => {
                matched += 1;
                of_answered += u64::from(a);
            }
            None => unmatched += 1,
        }
    }
    eprintln!(
        "{}: {} #82 frames, {matched} carry a command's set-point ({of_answered} from the state \
         it answered), {unmatched} others; bridge: {} sent, {} holds",
        s.name,
        frames.len(),
        o.link.commands_sent,
        o.link.hold_sent
    );
    assert!(
        unmatched <= o.link.hold_sent,
        "{unmatched} #82 frames carry no published command's set-point, but the bridge sent \
         only {} holds",
        o.link.hold_sent
    );
    let nominal = 1000.0 * PEER_SECONDS;
    assert!(
        matched as f64 >= 0.25 * nominal,
        "{matched} frames, expected about {nominal}"
    );
    assert!(
        of_answered * 2 >= matched,
        "{of_answered} of {matched} from the answered state"
    );
    assert_eq!(o.link.clamped, 0, "the set-points are inside rate_max_dps");
}
