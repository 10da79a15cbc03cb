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
