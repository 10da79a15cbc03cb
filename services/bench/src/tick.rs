//! `gecko bench tick`: one controller tick (state in, command out) per filter mode, split into
//! the tracking controller, the safety filter, and the publish of the command over iceoryx2.
//!
//! The states are those of a joint-filter run of the scenario, in order, so the filter is
//! active where it is in the scenario (a third of the ticks on the paper's); each tick is
//! timed piece by piece with CLOCK_MONOTONIC.

use gecko_config::Scenario;
use gecko_control::filter::{FilterInput, SafetyFilter};
use gecko_control::model::{body_torque, thrust_for_accel};
use gecko_control::{nominal, FilterMode, WallState};
use gecko_msgs::CommandSample;
use gecko_runtime::{make_node, now_ns, publisher, subscriber, topic};

use crate::{row, BenchError, Report};

fn other(e: impl std::fmt::Display) -> BenchError {
    BenchError::Other(e.to_string())
}

/// Runs the tick benchmark on up to `n` states of the scenario.
pub fn run(scenario: &Scenario, n: usize) -> Result<Report, BenchError> {
    let sim = gecko_sim::simulate(scenario).map_err(other)?;
    let states: Vec<(f64, WallState)> =
        sim.trace.iter().map(|r| (r.t, r.state.measure())).collect();
    let n = n.clamp(1, states.len().max(1));
    gecko_runtime::quiet_iceoryx2();
    let prefix = format!("gecko-bench-tick-{}", std::process::id());
    let node = make_node("gecko-bench-tick").map_err(other)?;
    let publisher = publisher::<topic::Command>(&node, &prefix).map_err(other)?;
    let subscriber = subscriber::<topic::Command>(&node, &prefix, 1).map_err(other)?;
    let mut report = Report::new("tick");
    report.settings.push(("n".into(), n.to_string()));
    report
        .settings
        .push(("config".into(), scenario.source.display().to_string()));
    // The joint filter twice: with its active-set fast path (the default) and with Clarabel
    // on every solving tick (the joint solve before the fast path).
    let runs = [
        ("none", FilterMode::None, true),
        ("paper", FilterMode::Paper, true),
        ("joint", FilterMode::Joint, true),
        ("joint-clarabel", FilterMode::Joint, false),
    ];
    for (name, mode, joint_fast_path) in runs {
        let p = &scenario.controller;
        let mut filter = SafetyFilter::new(
            gecko_control::FilterParams {
                mode,
                joint_fast_path,
                ..p.filter
            },
            p.model,
            p.limits,
            &p.obstacles,
        )
        .map_err(other)?;
        let (mut t_ctl, mut t_filter, mut t_pub, mut t_all) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (k, (t, x)) in states.iter().take(n).enumerate() {
            let t0 = now_ns();
            let pressing = *t < p.startup_press_s;
            let hold = nominal::hold(
                &p.gains,
                x,
                if pressing { states[0].1.beta } else { x.beta },
            );
            let nom = if pressing {
                hold
            } else {
                nominal::track(&p.gains, x, &p.trajectory.sample(t - p.startup_press_s))
            };
            let t1 = now_ns();
            let out = filter.filter(&FilterInput {
                state: x,
                nominal: (nom.tau_beta, nom.tau_gamma, nom.accel),
                brake_accel: hold.accel,
                dt: p.dt_s,
            });
            let thrust = thrust_for_accel(&p.model, x.beta, x.gamma, out.accel);
            let torque = body_torque(
                &p.model,
                x.gamma,
                x.beta_dot,
                x.gamma_dot,
                out.tau_beta,
                out.tau_gamma,
            );
            let t2 = now_ns();
            let sample = CommandSample {
                seq: k as u64 + 1,
                thrust_n: thrust,
                torque_nm: torque.into(),
                ..Default::default()
            };
            publisher
                .publish(sample)
                .map_err(|e| other(format!("{e:?}")))?;
            let t3 = now_ns();
            while let Ok(Some(_)) = subscriber.receive() {}
            t_ctl.push(t1 - t0);
            t_filter.push(t2 - t1);
            t_pub.push(t3 - t2);
            t_all.push(t3 - t0);
        }
        if let Some(stats) = filter.joint_stats() {
            report
                .settings
                .push((format!("{name} solves"), stats.describe()));
        }
        report.rows.push(row(format!("{name}: controller"), t_ctl));
        report
            .rows
            .push(row(format!("{name}: safety filter"), t_filter));
        report.rows.push(row(format!("{name}: publish"), t_pub));
        report.rows.push(row(format!("{name}: tick"), t_all));
    }
    report.notes.push(
        "controller = tracking law (9)-(14), 3.5; safety filter = filter + feedback linearisation to (f, tau^b); \
         publish = iceoryx2 loan + write + send of the 168-byte command. The joint filter solves nothing \
         when the nominal input already satisfies every barrier, so its distribution is bimodal; \
         joint-clarabel is the joint filter with its active-set fast path off (Clarabel on every \
         solving tick)."
            .into(),
    );
    Ok(report)
}
