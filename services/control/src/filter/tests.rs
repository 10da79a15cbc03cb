//! Tests of `filter`.

use super::*;
use crate::barrier::tests::Lcg;
use crate::barrier::{obstacle_constraint, slip_constraint, AccelModel, Frozen};
use crate::model::{grip_force, thrust_for_accel, ModelParams};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// argmin (u - u0)^2 s.t. c0 + c1 u >= 0 by Clarabel, from scratch (an independent solver).
fn clarabel_1d(u0: f64, cons: &[(f64, f64)]) -> Option<f64> {
    let p = CscMatrix::new(1, 1, vec![0, 1], vec![0], vec![2.0]);
    let q = [-2.0 * u0];
    let m = cons.len();
    let a = CscMatrix::new(
        m,
        1,
        vec![0, m],
        (0..m).collect(),
        cons.iter().map(|c| -c.1).collect(),
    );
    let b: Vec<f64> = cons.iter().map(|c| c.0).collect();
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .equilibrate_enable(false)
        .build()
        .ok()?;
    let mut s = DefaultSolver::new(
        &p,
        &q,
        &a,
        &b,
        &[SupportedConeT::NonnegativeConeT(m)],
        settings,
    )
    .ok()?;
    s.solve();
    if !matches!(
        s.solution.status,
        SolverStatus::Solved | SolverStatus::AlmostSolved
    ) {
        eprintln!(
            "clarabel: {:?} for u0 {u0} cons {cons:?}",
            s.solution.status
        );
    }
    matches!(
        s.solution.status,
        SolverStatus::Solved | SolverStatus::AlmostSolved
    )
    .then(|| s.solution.x[0])
}

fn random_state(r: &mut Lcg) -> WallState {
    let (beta, v) = (r.next(-0.8, 0.8), r.next(0.0, 0.6));
    WallState {
        y: r.next(-1.0, 1.0),
        z: r.next(-0.5, 2.0),
        y_dot: -beta.sin() * v,
        z_dot: beta.cos() * v,
        beta,
        gamma: r.next(0.05, 1.0),
        beta_dot: r.next(-1.0, 1.0),
        gamma_dot: r.next(-1.0, 1.0),
    }
}

#[test]
fn paper_closed_form_qps_match_clarabel_on_10000_random_states() {
    let m = ModelParams::PAPER;
    let obstacles = [
        Obstacle {
            centre: [-0.2, 1.0],
            radius_m: 0.5,
        },
        Obstacle {
            centre: [0.4, 0.3],
            radius_m: 0.2,
        },
    ];
    let mut r = Lcg(42);
    let (mut compared, mut degenerate) = (0, 0);
    for _ in 0..10_000 {
        let x = random_state(&mut r);
        let (tb0, tg0, a0) = (r.next(-5.0, 5.0), r.next(-5.0, 5.0), r.next(-2.0, 2.0));
        // The obstacle QP on tau_beta~ (both obstacles), then the slip QP on tau_gamma~.
        let obst: Vec<(f64, f64)> = obstacles
            .iter()
            .map(|o| {
                let c = obstacle_constraint(
                    &m,
                    &x,
                    o,
                    [8.0, 12.0, 6.0],
                    AccelModel::Fixed {
                        accel: a0,
                        rate: 0.0,
                    },
                );
                (c.k0, c.k_tb)
            })
            .collect();
        let p = project_1d(tb0, obst.iter().copied());
        if p.degenerate || p.infeasible {
            degenerate += 1;
            assert!(p.infeasible || obst.iter().any(|c| c.1.abs() <= DEGENERATE_EPS));
            continue;
        }
        let u = clarabel_1d(tb0, &obst).expect("a feasible QP is solved");
        assert!(
            (u - p.u).abs() <= 1e-6 * (1.0 + u.abs()),
            "obstacle QP: closed form {} vs Clarabel {u}",
            p.u
        );
        let f = thrust_for_accel(&m, x.beta, x.gamma, a0);
        let side = if grip_force(&m, x.speed(), x.beta, x.beta_dot) >= 0.0 {
            1.0
        } else {
            -1.0
        };
        let c = slip_constraint(
            &m,
            &x,
            0.5,
            side,
            [20.0, 10.0],
            &Frozen {
                accel: a0,
                thrust: f,
            },
        );
        let slip = [(c.k0 + c.k_tb * p.u + c.k_a * a0, c.k_tg)];
        let ps = project_1d(tg0, slip);
        let us = clarabel_1d(tg0, &slip).expect("one constraint with k_tg > 0 is feasible");
        assert!(
            (us - ps.u).abs() <= 1e-6 * (1.0 + us.abs()),
            "slip QP: closed form {} vs Clarabel {us}",
            ps.u
        );
        compared += 1;
    }
    assert!(
        compared >= 9_000,
        "only {compared} compared ({degenerate} degenerate)"
    );
}

/// Sweep scenario 10458884226405059478 (`gecko sweep --config configs/paper.toml --filter
/// joint --only 10458884226405059478`) at t = 1.674 s: turning at -0.69 rad/s with the pitch
/// near its limit, the nominal a (2.84 m/s^2) far outside the jerk window around the last
/// tick's (0.26-0.30). Frozen at the nominal a, the slip row showed tau_beta~ no effect
/// (m (g cos b - 2 a) against alpha4 m V) and the QP relaxed it by 11 N/s^2; frozen at a
/// reachable a, tau_beta~ can stop the turn and every row holds.
fn sweep_tick_10458884226405059478() -> (SafetyFilter, WallState, (f64, f64, f64)) {
    let mut params = crate::ControllerParams::paper_corrected();
    params.filter.mu = 0.6584871275567972;
    let obstacles = [
        (
            [0.34726292777887463, 1.4799240463693546],
            0.4219265140729308,
        ),
        (
            [0.41806065178119217, 1.7816414074749658],
            0.5080433622766881,
        ),
        (
            [-0.1589667409034612, -0.43945011264394174],
            0.3215309742291307,
        ),
        (
            [-0.10622052653783647, 0.8755124489859636],
            0.34437642919725364,
        ),
    ]
    .map(|(centre, radius_m)| Obstacle { centre, radius_m });
    let mut f = SafetyFilter::new(params.filter, params.model, params.limits, &obstacles)
        .expect("the joint QP builds");
    f.last_thrust = Some(12.770501967800989);
    let x = WallState {
        y: 0.005378573341670717,
        z: 0.05938440936099205,
        y_dot: 0.04127981238292494,
        z_dot: 0.1917380135640663,
        beta: -0.21205599939586475,
        gamma: 0.7595772716972783,
        beta_dot: -0.688977213563206,
        gamma_dot: 0.7479761215254316,
    };
    (
        f,
        x,
        (3.944363622042226, -5.331314033051447, 2.8417182761339657),
    )
}

#[test]
fn joint_grip_rows_are_frozen_at_a_reachable_acceleration() {
    let (mut f, x, nominal) = sweep_tick_10458884226405059478();
    let out = f.filter(&FilterInput {
        state: &x,
        nominal,
        brake_accel: 0.0,
        dt: 0.001,
    });
    assert!(
        !matches!(
            out.status,
            FilterStatus::SlackUsed | FilterStatus::SolverFallback
        ),
        "{out:?}"
    );
    // The answer keeps the slip ECBF with the products evaluated at its own a and thrust
    // (nothing frozen), to first order in what freezing leaves out.
    let m = ModelParams::PAPER;
    let mu = 0.6584871275567972 * 0.9;
    let exact = Frozen {
        accel: out.accel,
        thrust: thrust_for_accel(&m, x.beta, x.gamma, out.accel),
    };
    for side in [1.0, -1.0] {
        let c = slip_constraint(&m, &x, mu, side, [20.0, 10.0], &exact);
        let v = c.eval(out.tau_beta, out.tau_gamma, out.accel);
        assert!(v >= -1e-6, "side {side}: {v}");
    }
    // And a stays inside the jerk window around the last tick's.
    let a_held = crate::model::accel_for_thrust(&m, x.beta, x.gamma, 12.770501967800989);
    assert!((out.accel - a_held).abs() <= 20.0 * 0.001 + 1e-9, "{out:?}");
}

#[test]
fn project_1d_reports_degenerate_and_infeasible() {
    // 0 u >= 1 cannot be met by any u.
    let p = project_1d(3.0, [(-1.0, 0.0)]);
    assert!(p.degenerate && !p.infeasible && p.u == 3.0);
    // u >= 2 and u <= 1.
    let p = project_1d(0.0, [(-2.0, 1.0), (1.0, -1.0)]);
    assert!(p.infeasible && (p.u - 1.5).abs() < 1e-12);
    // u >= 2 only: clamp up.
    assert_eq!(project_1d(0.0, [(-2.0, 1.0)]).u, 2.0);
}

/// A joint filter of the paper config over `obstacles`, culled or not.
fn joint_filter(obstacles: &[Obstacle], cull: bool) -> SafetyFilter {
    let p = crate::ControllerParams::paper_corrected();
    let params = FilterParams {
        joint_cull: cull,
        ..p.filter
    };
    SafetyFilter::new(params, p.model, p.limits, obstacles).expect("the joint QP builds")
}

/// Obstacles near the random states of [`random_state`] and a lattice of `n` far ones
/// (windows 3 m apart from 30 m up).
fn near_and_far(r: &mut Lcg, n: usize) -> Vec<Obstacle> {
    let mut out: Vec<Obstacle> = (0..4)
        .map(|_| Obstacle {
            centre: [r.next(-1.5, 1.5), r.next(-1.0, 3.0)],
            radius_m: r.next(0.1, 0.5),
        })
        .collect();
    out.extend((0..n).map(|i| Obstacle {
        centre: [-30.0 + 3.0 * (i % 20) as f64, 30.0 + 3.0 * (i / 20) as f64],
        radius_m: 0.6,
    }));
    out
}

/// Culled and full filters on the same random ticks with 200 far obstacles and 4 near ones.
/// The claim is about the QP: every obstacle the culled filter leaves out has a positive row
/// at both filters' answers (and at the nominal when taken as it is), so it is inactive at
/// the optimum and the two QPs have the same solution. Clarabel's answers to the two forms
/// are compared on whole runs (tests/cull.rs): on random ticks like these, many of which need
/// slack, its duality-gap tolerance is relative to a cost of order w_a (a - a0)^2 ~ 1e4, and
/// the low-weight inputs of either form can sit 1e-3 off the optimum.
#[test]
fn rows_the_culled_joint_filter_leaves_out_are_positive_at_both_answers() {
    let mut r = Lcg(21);
    let m = ModelParams::PAPER;
    let (mut checked, mut culled_rows) = (0, 0);
    for case in 0..20 {
        let obstacles = near_and_far(&mut r, 200);
        let (mut culled, mut full) = (
            joint_filter(&obstacles, true),
            joint_filter(&obstacles, false),
        );
        let alphas = culled.params.obstacle_alphas;
        for _ in 0..50 {
            let x = random_state(&mut r);
            let thrust = r.next(5.0, 15.0);
            culled.last_thrust = Some(thrust);
            full.last_thrust = Some(thrust);
            let input = FilterInput {
                state: &x,
                nominal: (r.next(-5.0, 5.0), r.next(-5.0, 5.0), r.next(-1.0, 1.0)),
                brake_accel: -1.0,
                dt: 0.001,
            };
            let a_held = crate::model::accel_for_thrust(&m, x.beta, x.gamma, thrust);
            let (a, b) = (culled.filter(&input), full.filter(&input));
            let kept = culled
                .culled
                .as_ref()
                .map(|c| c.found.clone())
                .unwrap_or_default();
            for (i, o) in culled.inflated.iter().enumerate() {
                if kept.contains(&i) {
                    continue;
                }
                let c = obstacle_constraint(
                    &m,
                    &x,
                    o,
                    alphas,
                    AccelModel::Decision {
                        step_from: Some((a_held, 0.001)),
                    },
                );
                // The cascade fallback answers are not in the QP's box.
                for out in [&a, &b] {
                    if out.status != FilterStatus::SolverFallback {
                        let v = c.eval(out.tau_beta, out.tau_gamma, out.accel);
                        assert!(
                            v > 0.0,
                            "case {case}: obstacle {i} left out, row {v}: {out:?}"
                        );
                        checked += 1;
                    }
                }
            }
        }
        let stats = culled.cull_stats().expect("culling");
        assert_eq!(stats.full_fallbacks, 0, "case {case}: {stats:?}");
        culled_rows = culled_rows.max(stats.max_rows);
    }
    assert!(checked > 300_000, "only {checked} rows checked");
    // The far lattice never entered: at most the 4 near obstacles did.
    assert!(culled_rows <= 4, "{culled_rows} obstacle rows");
}

/// Beyond the capacity's envelope (heading and pitch rates of 50 rad/s, far above
/// CAPACITY_RATE_RAD_S) on a dense map, D grows past the capacity's: the tick takes every
/// obstacle's row (the full QP), counts it, and gives the full filter's answer.
#[test]
fn a_tick_that_finds_more_obstacles_than_the_capacity_solves_the_full_qp_and_counts_it() {
    let obstacles: Vec<Obstacle> = (0..900)
        .map(|i| Obstacle {
            centre: [-45.0 + 3.0 * (i % 30) as f64, -45.0 + 3.0 * (i / 30) as f64],
            radius_m: 0.3,
        })
        .collect();
    let (mut culled, mut full) = (
        joint_filter(&obstacles, true),
        joint_filter(&obstacles, false),
    );
    let capacity = culled.cull_capacity().expect("culling");
    assert!(capacity < obstacles.len(), "capacity {capacity}");
    let (beta, v) = (0.3f64, 0.35);
    let x = WallState {
        y: 1.5,
        z: 1.5,
        y_dot: -beta.sin() * v,
        z_dot: beta.cos() * v,
        beta,
        gamma: 0.5,
        beta_dot: 50.0,
        gamma_dot: -50.0,
    };
    let input = FilterInput {
        state: &x,
        nominal: (0.0, 0.0, 0.0),
        brake_accel: -1.0,
        dt: 0.001,
    };
    let (a, b) = (culled.filter(&input), full.filter(&input));
    let stats = culled.cull_stats().expect("culling");
    let p = crate::ControllerParams::paper_corrected();
    let d_cap = capacity_radius(&p.filter, &p.model, &p.limits, 0.32);
    assert!(
        stats.max_radius_m > d_cap,
        "{stats:?}, capacity's D {d_cap}"
    );
    assert_eq!(stats.full_fallbacks, 1, "{stats:?}");
    assert_eq!(a, b, "the full QP is the same solver on the same rows");
}

/// The grid's nearest h_obst is the least over every obstacle, to the bit, anywhere on and off
/// the map (the facade-like lattice and near obstacles of different radii).
#[test]
fn the_nearest_h_through_the_grid_is_the_least_over_every_obstacle() {
    let mut r = Lcg(8);
    let obstacles = near_and_far(&mut r, 300);
    let (culled, full) = (
        joint_filter(&obstacles, true),
        joint_filter(&obstacles, false),
    );
    for _ in 0..5000 {
        let (y, z) = (r.next(-80.0, 80.0), r.next(-40.0, 120.0));
        let want = obstacles
            .iter()
            .map(|o| o.h(y, z))
            .fold(f64::INFINITY, f64::min);
        assert_eq!(culled.nearest_h(y, z), want, "at ({y}, {z})");
        assert_eq!(full.nearest_h(y, z), want);
    }
    assert_eq!(joint_filter(&[], true).nearest_h(0.0, 0.0), f64::INFINITY);
}

#[test]
fn a_filter_status_byte_maps_back_to_its_status_and_no_other_byte_does() {
    for s in FilterStatus::ALL {
        assert_eq!(FilterStatus::try_from(s as u8), Ok(s));
    }
    for b in 6..=u8::MAX {
        assert_eq!(FilterStatus::try_from(b), Err(UnknownFilterStatus(b)));
    }
    let trouble: Vec<_> = FilterStatus::ALL
        .into_iter()
        .filter(|s| s.is_trouble())
        .collect();
    assert_eq!(
        trouble,
        [
            FilterStatus::SlackUsed,
            FilterStatus::Degenerate,
            FilterStatus::Infeasible,
            FilterStatus::SolverFallback
        ]
    );
    let names: std::collections::HashSet<_> = FilterStatus::ALL.map(FilterStatus::name).into();
    assert_eq!(
        names.len(),
        FilterStatus::ALL.len(),
        "two statuses share a name"
    );
}
