//! The planner makes the drone live: each case the issue listed (the joint filter alone
//! stops there for good) reaches its goal with both barriers kept in the plant's truth, and
//! goals beside and below the start are reached by switchbacks.

use gecko_config::Scenario;
use gecko_control::{Obstacle, Trajectory};

/// The paper's scenario with the planner on.
fn paper() -> Scenario {
    gecko_sim::with_planner(
        Scenario::from_file(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../configs/paper.toml"
        ))
        .unwrap_or_else(|e| panic!("{e}")),
        true,
    )
}

fn obstacle(y: f64, z: f64, r: f64) -> Obstacle {
    Obstacle {
        centre: [y, z],
        radius_m: r,
    }
}

fn with_mu(mut s: Scenario, mu: f64) -> Scenario {
    s.plant.mu_static = mu;
    s.plant.mu_kinetic = 0.8 * mu;
    s.controller.filter.mu = mu;
    s
}

/// Runs `s` and asserts: safe in the plant's truth, reachable, goal reached.
fn reaches(name: &str, s: &Scenario) -> gecko_sim::Summary {
    let run = gecko_sim::simulate(s).unwrap_or_else(|e| panic!("{name}: {e}"));
    let sum = run.summary;
    let text = gecko_sim::describe(&sum);
    assert!(gecko_sim::is_safe(&sum), "{name}: a barrier broke\n{text}");
    assert!(
        sum.reachable,
        "{name}: the planner found no path ({:?})\n{text}",
        sum.unreachable_reason
    );
    assert!(sum.goal_reached, "{name}: goal not reached\n{text}");
    eprintln!("{name}: {text}");
    sum
}

#[test]
fn a_big_obstacle_straight_ahead_is_passed() {
    let mut s = paper();
    s.controller.obstacles = vec![obstacle(0.0, 1.5, 0.6)];
    reaches("r 0.6 at (0, 1.5)", &s);
}

#[test]
fn a_line_through_the_obstacle_centre_is_followed_around_it() {
    let mut s = paper();
    s.controller.trajectory = Trajectory::Line {
        start: [0.0, 0.0],
        velocity: [-0.04, 0.2],
    };
    reaches("line through the centre", &s);
}

#[test]
fn low_friction_paper_scenario_is_reached_inside_the_narrow_cone() {
    reaches("mu 0.3", &with_mu(paper(), 0.3));
}

#[test]
fn a_fast_line_into_an_obstacle_just_off_its_axis() {
    let mut s = paper();
    s.controller.trajectory = Trajectory::Line {
        start: [0.0, 0.0],
        velocity: [0.0, 0.3],
    };
    s.controller.obstacles = vec![obstacle(0.1, 1.5, 0.4)];
    s.duration_s = 12.0;
    reaches("0.3 m/s line, r 0.4 off axis", &s);
}

#[test]
fn four_obstacles_around_the_paper_path() {
    let mut s = paper();
    s.controller.obstacles = vec![
        obstacle(-0.2, 1.0, 0.5),
        obstacle(0.6, 1.6, 0.3),
        obstacle(-0.1, 2.3, 0.3),
        obstacle(0.5, 3.0, 0.25),
    ];
    reaches("four obstacles", &s);
}

#[test]
fn a_target_that_a_detour_puts_behind_is_caught_up() {
    let mut s = paper();
    s.controller.trajectory = Trajectory::Line {
        start: [0.0, 0.0],
        velocity: [0.0, 0.2],
    };
    s.controller.obstacles = vec![obstacle(0.0, 1.2, 0.5)];
    let sum = reaches("catch up", &s);
    assert!(sum.target_on_time, "the detour should catch the target up");
}

#[test]
fn a_fast_start_with_an_obstacle_ahead() {
    let mut s = paper();
    s.initial.speed = 0.3;
    s.controller.obstacles = vec![obstacle(0.0, 0.9, 0.4)];
    reaches("fast start", &s);
}

#[test]
fn a_goal_beside_the_start_is_reached_by_switchbacks() {
    let mut s = paper();
    s.controller.obstacles = vec![];
    s.controller.trajectory =
        Trajectory::waypoints(&[[0.0, 0.0], [-1.5, 0.0]], 0.2).unwrap_or_else(|e| panic!("{e}"));
    let sum = reaches("goal 1.5 m to the side", &s);
    assert!(
        !sum.target_on_time,
        "a sideways target leaves the cone: reported"
    );
}

#[test]
fn a_goal_below_the_start_is_reached_driving_backwards() {
    let mut s = paper();
    s.controller.trajectory =
        Trajectory::waypoints(&[[0.0, 0.0], [0.4, -1.5]], 0.2).unwrap_or_else(|e| panic!("{e}"));
    s.controller.obstacles = vec![obstacle(0.2, -0.8, 0.3)];
    reaches("goal below, past an obstacle", &s);
}

/// Runs `s`, whose goal the planner cannot reach, and asserts: safe in the plant's truth, not
/// reached, and the drone at the end inside the working area and off every margin, at the
/// nearest safe point the summary reports, nearer the goal than the start.
fn stays_safe_short_of(name: &str, s: &Scenario, reason: &str) -> gecko_sim::Summary {
    let run = gecko_sim::simulate(s).unwrap_or_else(|e| panic!("{name}: {e}"));
    let sum = run.summary;
    let text = gecko_sim::describe(&sum);
    assert!(gecko_sim::is_safe(&sum), "{name}: a barrier broke\n{text}");
    assert!(!sum.reachable && !sum.goal_reached, "{name}\n{text}");
    assert_eq!(sum.unreachable_reason.as_deref(), Some(reason), "{name}");
    let point = sum
        .nearest_safe_point
        .unwrap_or_else(|| panic!("{name}: no nearest safe point\n{text}"));
    let end = run
        .trace
        .last()
        .unwrap_or_else(|| panic!("{name}: no trace"));
    let at = [end.state.y, end.state.z];
    let tol = s.goal_tolerance_m;
    assert!(
        (at[0] - point[0]).hypot(at[1] - point[1]) <= tol,
        "{name}: ends at {at:?}, not at the point {point:?}\n{text}"
    );
    let margin = s.controller.filter.joint_margin_m;
    let [y0, y1, z0, z1] = s.wall_area_m;
    assert!(
        at[0] >= y0 + margin - tol && at[0] <= y1 - margin + tol && at[1] >= z0 + margin - tol,
        "{name}: ends at {at:?}, outside the working area"
    );
    assert!(
        at[1] <= z1 - margin + 1e-3,
        "{name}: ends at {at:?}, above the area's top"
    );
    for o in &s.controller.obstacles {
        let d = (at[0] - o.centre[0]).hypot(at[1] - o.centre[1]) - o.radius_m;
        assert!(
            d >= margin - 1e-3,
            "{name}: ends {d:.4} m from an obstacle's edge"
        );
    }
    let (goal, _) = gecko_sim::goal_of(s);
    let reported = sum.nearest_safe_distance_m.unwrap_or(f64::NAN);
    let actual = (point[0] - goal[0]).hypot(point[1] - goal[1]);
    assert!(
        (reported - actual).abs() < 1e-9,
        "{name}: {reported} vs {actual}"
    );
    let from_start = (s.initial.y - goal[0]).hypot(s.initial.z - goal[1]);
    assert!(
        reported < from_start,
        "{name}: the point is no nearer the goal than the start"
    );
    assert!(
        text.contains("nearest safe point"),
        "{name}: not said\n{text}"
    );
    eprintln!("{name}: {text}");
    sum
}

#[test]
fn a_goal_above_the_working_area_leaves_the_drone_at_the_area_s_top_edge() {
    let mut s = paper();
    s.wall_area_m = [-2.0, 2.0, -1.0, 3.0];
    s.controller.planner.area_m = s.wall_area_m;
    let sum = stays_safe_short_of("area top 3 m", &s, "goal outside the wall's working area");
    // The goal is 0.8 m above the area: the nearest safe point is on its top edge.
    let d = sum.nearest_safe_distance_m.unwrap_or(f64::NAN);
    assert!((0.78..0.9).contains(&d), "{d}");
}

#[test]
fn a_goal_inside_an_obstacle_s_margin_leaves_the_drone_at_the_margin_s_edge() {
    let mut s = paper();
    // The goal (0.2, 3.8) 5 cm below the centre of an obstacle of radius 0.3.
    s.controller.obstacles.push(obstacle(0.2, 3.85, 0.3));
    let sum = stays_safe_short_of(
        "goal in an obstacle",
        &s,
        "goal inside an obstacle's margin",
    );
    let d = sum.nearest_safe_distance_m.unwrap_or(f64::NAN);
    // The margin's edge is 0.27 m from the goal; the nearest reachable cell a cell more.
    assert!((0.27..0.35).contains(&d), "{d}");
}

#[test]
fn a_goal_a_little_inside_a_margin_is_reachable_within_the_tolerance() {
    let mut s = paper();
    // The margin's edge 2 mm beyond the goal (0.2, 3.8): a safe point within 5 cm exists.
    let r = 0.3;
    s.controller.obstacles.push(obstacle(
        0.2,
        3.8 + r + s.controller.filter.joint_margin_m - 0.002,
        r,
    ));
    let sum = reaches("goal 2 mm inside a margin", &s);
    assert!(sum
        .nearest_safe_distance_m
        .is_some_and(|d| d <= s.goal_tolerance_m));
}
