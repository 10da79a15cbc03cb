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

/// The obstacle-count rows: (obstacles, culled), the scenario's obstacles first, then the
/// facade map's.
pub const OBSTACLE_ROWS: [(usize, bool); 5] = [
    (1, true),
    (10, true),
    (100, true),
    (1000, true),
    (1000, false),
];

/// The obstacle-count rows run over at most this many ticks from the end of the start-up
/// press (the paper's obstacle is passed within them): the full QP over 1000 obstacles takes
/// milliseconds a solving tick.
pub const OBSTACLE_ROW_TICKS: usize = 4000;

/// Times ticks of one filter over a run's states.
struct Timer<'a> {
    scenario: &'a Scenario,
    states: &'a [(f64, WallState)],
    publisher: &'a gecko_runtime::Publisher<topic::Command>,
    subscriber: &'a gecko_runtime::Subscriber<topic::Command>,
}

impl Timer<'_> {
    /// [controller, safety filter, publish, tick] per tick [ns].
    fn run(&self, filter: &mut SafetyFilter) -> Result<[Vec<u64>; 4], BenchError> {
        let p = &self.scenario.controller;
        let states = self.states;
        let (mut t_ctl, mut t_filter, mut t_pub, mut t_all) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let beta0 = states.first().map_or(0.0, |s| s.1.beta);
        for (k, (t, x)) in states.iter().enumerate() {
            let t0 = now_ns();
            let pressing = *t < p.startup_press_s;
            let hold = nominal::hold(&p.gains, x, if pressing { beta0 } else { x.beta });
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
            self.publisher
                .publish(sample)
                .map_err(|e| other(format!("{e:?}")))?;
            let t3 = now_ns();
            while let Ok(Some(_)) = self.subscriber.receive() {}
            t_ctl.push(t1 - t0);
            t_filter.push(t2 - t1);
            t_pub.push(t3 - t2);
            t_all.push(t3 - t0);
        }
        Ok([t_ctl, t_filter, t_pub, t_all])
    }
}

/// Runs the tick benchmark on up to `n` states of the scenario; with `facade`, also the joint
/// filter's tick against the number of obstacles ([`OBSTACLE_ROWS`]): the scenario's obstacles
/// plus the facade's others.
pub fn run(scenario: &Scenario, facade: Option<&Scenario>, n: usize) -> Result<Report, BenchError> {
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
    let p = &scenario.controller;
    let mut timer = Timer {
        scenario,
        states: &states[..n],
        publisher: &publisher,
        subscriber: &subscriber,
    };
    // The joint filter twice: with its active-set fast path (the default) and with Clarabel
    // on every solving tick (the joint solve before the fast path).
    let runs = [
        ("none", FilterMode::None, true),
        ("paper", FilterMode::Paper, true),
        ("joint", FilterMode::Joint, true),
        ("joint-clarabel", FilterMode::Joint, false),
    ];
    for (name, mode, joint_fast_path) in runs {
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
        let [t_ctl, t_filter, t_pub, t_all] = timer.run(&mut filter)?;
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
    if let Some(facade) = facade {
        // The scenario's obstacles, then the facade's others, in the facade's order.
        let mut obstacles = p.obstacles.clone();
        obstacles.extend(
            facade
                .controller
                .obstacles
                .iter()
                .filter(|o| !p.obstacles.contains(o)),
        );
        let start = ((p.startup_press_s / p.dt_s).round() as usize).min(states.len() - 1);
        let end = (start + n.min(OBSTACLE_ROW_TICKS)).min(states.len());
        timer.states = &states[start..end];
        for (count, cull) in OBSTACLE_ROWS {
            if count > obstacles.len() {
                continue;
            }
            let mut filter = SafetyFilter::new(
                gecko_control::FilterParams {
                    mode: FilterMode::Joint,
                    joint_cull: cull,
                    ..p.filter
                },
                p.model,
                p.limits,
                &obstacles[..count],
            )
            .map_err(other)?;
            let [_, _, _, t_all] = timer.run(&mut filter)?;
            let how = if cull { "culled" } else { "full" };
            if let (Some(capacity), Some(stats)) = (filter.cull_capacity(), filter.cull_stats()) {
                report.settings.push((
                    format!("{count} obstacles (culled)"),
                    format!(
                        "capacity {capacity} rows; at most {} rows a tick, D up to {:.1} m, {} full-QP fallbacks",
                        stats.max_rows, stats.max_radius_m, stats.full_fallbacks
                    ),
                ));
            }
            report.rows.push(row(
                format!("joint, {count} obstacles ({how}): tick"),
                t_all,
            ));
        }
        report.settings.push((
            "obstacle rows".into(),
            format!(
                "{}: the ticks from {:.1} s to {:.1} s, the scenario's obstacles and then the map's",
                facade.source.display(),
                start as f64 * p.dt_s,
                end as f64 * p.dt_s
            ),
        ));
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
