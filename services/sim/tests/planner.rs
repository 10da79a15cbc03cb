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
