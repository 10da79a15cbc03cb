//! Tests of the crate root.

use super::*;
use gecko_control::{Obstacle, Trajectory};

/// At rest at the origin at t = 0.
const ORIGIN: Start = Start {
    position: [0.0, 0.0],
    t: 0.0,
};

fn params(obstacles: Vec<Obstacle>, trajectory: Trajectory) -> ControllerParams {
    let mut p = ControllerParams::paper_corrected();
    p.planner.enabled = true;
    p.obstacles = obstacles;
    p.trajectory = trajectory;
    p
}

fn ob(y: f64, z: f64, r: f64) -> Obstacle {
    Obstacle {
        centre: [y, z],
        radius_m: r,
    }
}

fn to(points: &[[f64; 2]]) -> Trajectory {
    Trajectory::waypoints(points, 0.2).unwrap_or_else(|e| panic!("{e}"))
}

/// An independent check of a plan: its reference sampled every 10 ms (not the planner's
/// lattice or legs) keeps every obstacle's margin, scanned over the whole list, and
/// where it moves on a leg its direction is inside the grip cone, up or down; it ends at the
/// goal.
fn check(p: &ControllerParams, plan: &Plan, goal_time: f64) {
    let end = check_path(p, plan, goal_time);
    let g = plan.reference.target(goal_time).p;
    let last = plan.reference.sample(end).target.p;
    assert!((g - last).norm() < 1e-9, "ends at {last:?}, goal {g:?}");
}

/// [`check`] but for where the plan ends; returns the time it was checked to.
fn check_path(p: &ControllerParams, plan: &Plan, goal_time: f64) -> f64 {
    let cone = max_heading(&p.filter) * p.planner.cone_fraction;
    let margin = p.filter.joint_margin_m;
    let end = plan.arrival_s.max(goal_time) + 2.0;
    let mut t = 0.0;
    let pieces = plan.reference.pieces();
    while t < end {
        let s = plan.reference.sample(t);
        let q = s.target.p;
        for o in &p.obstacles {
            let d = (q.x - o.centre[0]).hypot(q.y - o.centre[1]) - o.radius_m;
            assert!(d >= margin - 1e-9, "t {t}: {d} m from an edge at {q:?}");
        }
        // Inside the working area, by the margin.
        let [y0, y1, z0, z1] = p.planner.area_m;
        assert!(
            q.x >= y0 + margin - 1e-9
                && q.x <= y1 - margin + 1e-9
                && q.y >= z0 + margin - 1e-9
                && q.y <= z1 - margin + 1e-9,
            "t {t}: {q:?} outside the area {:?}",
            p.planner.area_m
        );
        let i = pieces.partition_point(|x| x.t0() <= t).max(1) - 1;
        let v = s.target.v;
        if matches!(pieces[i], Piece::Leg { .. }) && v.norm() > 1e-6 {
            let off_vertical = v.x.abs().atan2(v.y.abs());
            assert!(
                off_vertical <= cone + 1e-9,
                "t {t}: moving {off_vertical} rad off the vertical, cone {cone}"
            );
        }
        t += 0.01;
    }
    end
}

#[test]
fn the_paper_detour_is_clear_of_the_obstacle_and_inside_the_cone() {
    let p = params(
        vec![ob(-0.2, 1.0, 0.5)],
        ControllerParams::paper_corrected().trajectory,
    );
    let plan = plan(&p, ORIGIN, 19.0);
    assert!(plan.reachable() && plan.on_time, "{plan:?}");
    assert!(plan.legs >= 1);
    check(&p, &plan, 19.0);
}

#[test]
fn a_free_target_is_followed_as_it_is() {
    let p = params(vec![], ControllerParams::paper_corrected().trajectory);
    let plan = plan(&p, ORIGIN, 19.0);
    assert_eq!(plan.legs, 0);
    assert!(plan.on_time && plan.reachable());
    assert_eq!(plan.reference.pieces(), &[Piece::Follow { t0: 0.0 }]);
}

#[test]
fn switchbacks_reach_goals_beside_and_below_the_start() {
    for goal in [[-2.0, 0.0], [1.5, 0.2], [0.8, -1.5], [-1.2, -0.3]] {
        let p = params(
            vec![ob(goal[0] * 0.5, goal[1] * 0.5 + 0.1, 0.15)],
            to(&[[0.0, 0.0], goal]),
        );
        let plan = plan(&p, ORIGIN, 15.0);
        assert!(plan.reachable(), "goal {goal:?}: {:?}", plan.unreachable);
        assert!(
            !plan.on_time,
            "goal {goal:?}: a sideways target cannot be tracked in time"
        );
        check(&p, &plan, 15.0);
        if goal[1].abs() < goal[0].abs() {
            assert!(
                plan.cusps >= 1,
                "goal {goal:?} beside the start needs a reversal"
            );
        }
    }
}

/// A goal far beside the start on an open wall takes one reversal, both legs along the
/// cone's edge: the length is the least a path inside the cone can have, |dy| / sin(cone)
/// (to the approach leg's few centimetres), however coarse the lattice's directions are,
/// and the lattice box leaves the room for the climb.
#[test]
fn a_goal_far_beside_the_start_takes_one_reversal_along_the_cone_edge() {
    let goal = [-4.4, 2.4];
    let mut p = params(vec![ob(3.0, -3.0, 0.2)], to(&[[0.0, 0.0], goal]));
    // tan(cone) 0.48: between the lattice's steepest slopes 2/5 and 1/2.
    p.filter.mu = 0.45;
    // The target reaches the goal at about 37 s (waypoints at a peak of 0.2 m/s).
    let plan = plan(&p, ORIGIN, 60.0);
    assert!(plan.reachable(), "{:?}", plan.unreachable);
    check(&p, &plan, 60.0);
    let cone = max_heading(&p.filter) * p.planner.cone_fraction;
    let least = goal[0].abs() / cone.sin();
    assert_eq!(plan.cusps, 1, "{:?}", plan.path);
    assert!(
        plan.length_m >= least - 0.1 && plan.length_m <= least + 0.5,
        "length {} vs the least {least}: {:?}",
        plan.length_m,
        plan.path
    );
}

#[test]
fn random_scenes_give_clear_plans_inside_the_cone() {
    let mut x = 0x9e3779b97f4a7c15u64;
    let mut rnd = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut reachable = 0;
    for _ in 0..40 {
        let goal = [rnd() * 4.0 - 2.0, rnd() * 5.0 - 1.0];
        let mut obstacles = Vec::new();
        while obstacles.len() < 3 {
            let o = ob(rnd() * 4.0 - 2.0, rnd() * 5.0 - 1.0, 0.15 + rnd() * 0.4);
            let far =
                |q: [f64; 2]| (q[0] - o.centre[0]).hypot(q[1] - o.centre[1]) > o.radius_m + 0.2;
            if far([0.0, 0.0]) && far(goal) {
                obstacles.push(o);
            }
        }
        let p = params(obstacles, to(&[[0.0, 0.0], goal]));
        let plan = plan(&p, ORIGIN, 20.0);
        if plan.reachable() {
            reachable += 1;
            check(&p, &plan, 20.0);
        }
    }
    assert!(reachable >= 35, "only {reachable} of 40 reachable");
}

#[test]
fn each_unreachable_reason_is_found() {
    let start = ORIGIN;
    // The goal inside an obstacle's margin.
    let p = params(vec![ob(0.0, 2.0, 0.3)], to(&[[0.0, 0.0], [0.0, 1.71]]));
    assert_eq!(
        plan(&p, start, 15.0).unreachable,
        Some(Unreachable::GoalInMargin)
    );
    // The goal inside a ring of obstacles.
    let ring: Vec<Obstacle> = (0..16)
        .map(|k| {
            let a = f64::from(k) * std::f64::consts::TAU / 16.0;
            ob(1.5 * a.cos(), 2.0 + 1.5 * a.sin(), 0.35)
        })
        .collect();
    let p = params(ring, to(&[[0.0, 0.0], [0.0, 2.0]]));
    assert_eq!(
        plan(&p, start, 15.0).unreachable,
        Some(Unreachable::Enclosed)
    );
    // Almost no grip: the cone is too narrow for any lattice move off the vertical, and
    // the goal is beside the start.
    let mut p = params(vec![], to(&[[0.0, 0.0], [1.0, 0.0]]));
    p.filter.mu = 0.005;
    assert_eq!(
        plan(&p, start, 15.0).unreachable,
        Some(Unreachable::NoGripPath)
    );
    // The goal beyond the wall's working area.
    let mut p = params(vec![], to(&[[0.0, 0.0], [0.0, 2.0]]));
    p.planner.area_m = [-5.0, 5.0, -1.0, 1.5];
    assert_eq!(
        plan(&p, start, 15.0).unreachable,
        Some(Unreachable::OutsideArea)
    );
}

/// A goal beside the start on a wall whose working area is a strip 1.6 m high: the plan
/// stays inside it (the independent sampler checks every point), with the more reversals
/// that the strip asks for than the open wall's one.
#[test]
fn a_plan_stays_inside_the_walls_working_area() {
    let goal = [-2.5, 0.3];
    let mut open = params(vec![], to(&[[0.0, 0.0], goal]));
    open.filter.mu = 0.45;
    let wide = plan(&open, ORIGIN, 60.0);
    let mut strip = open.clone();
    strip.planner.area_m = [-4.0, 1.0, -0.6, 1.0];
    let narrow = plan(&strip, ORIGIN, 60.0);
    assert!(narrow.reachable(), "{:?}", narrow.unreachable);
    check(&strip, &narrow, 60.0);
    assert!(
        narrow.cusps > wide.cusps,
        "strip {} reversals, open wall {}",
        narrow.cusps,
        wide.cusps
    );
}

/// For each goal the planner cannot reach, its plan drives to a fallback point that is safe
/// (inside the area less the margin, off every margin), nearer the goal than the start, with
/// its distance to the goal right, and holds there; the reference keeps every margin, the
/// area and the cone all the way ([`check`]).
#[test]
fn an_unreachable_goal_gets_a_plan_to_the_nearest_safe_point_and_a_hold_there() {
    let line = to(&[[0.0, 0.0], [0.3, 3.0]]);
    let ring: Vec<Obstacle> = (0..16)
        .map(|i| {
            let a = f64::from(i) * std::f64::consts::PI / 8.0;
            ob(0.3 + 0.8 * a.cos(), 3.0 + 0.8 * a.sin(), 0.25)
        })
        .collect();
    let mut outside = params(vec![], line);
    outside.planner.area_m = [-2.0, 2.0, -1.0, 2.0];
    let cases = [
        ("outside the area", outside, Unreachable::OutsideArea),
        (
            "in a margin",
            params(vec![ob(0.3, 3.1, 0.3)], line),
            Unreachable::GoalInMargin,
        ),
        ("enclosed", params(ring, line), Unreachable::Enclosed),
    ];
    for (name, p, why) in cases {
        // Long enough for the line to end at its last point (the goal).
        let goal_time = 60.0;
        let plan = plan(&p, ORIGIN, goal_time);
        assert_eq!(plan.unreachable, Some(why), "{name}");
        let f = plan
            .fallback
            .unwrap_or_else(|| panic!("{name}: no fallback point"));
        let goal = [0.3, 3.0];
        let d = (f.point[0] - goal[0]).hypot(f.point[1] - goal[1]);
        assert!((d - f.distance_m).abs() < 1e-12, "{name}: {f:?}, {d}");
        assert!(
            d < goal[1] - 0.5,
            "{name}: {f:?} is not nearer the goal than the start"
        );
        let held = plan.reference.sample(plan.arrival_s + 100.0).target.p;
        assert!(
            (held.x - f.point[0]).abs() < 1e-9 && (held.y - f.point[1]).abs() < 1e-9,
            "{name}: holds at {held:?}, not at {f:?}"
        );
        check_path(&p, &plan, goal_time);
    }
}
