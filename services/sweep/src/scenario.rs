//! One randomised scenario, drawn from [`Ranges`] and a seed alone.

use gecko_config::Scenario;
use gecko_control::{Obstacle, Trajectory};
use serde::{Deserialize, Serialize};

use crate::ranges::Ranges;
use crate::rng::Rng;

/// The kind of target a scenario follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    /// The paper's sine-then-climb.
    Paper,
    /// A straight line at a random angle.
    Line,
    /// Straight segments through random points.
    Waypoints,
}

impl Shape {
    /// The name in the CSV and the ranges.
    pub fn name(self) -> &'static str {
        match self {
            Shape::Paper => "paper",
            Shape::Line => "line",
            Shape::Waypoints => "waypoints",
        }
    }
}

/// How an obstacle was placed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Placement {
    /// On the target's final point.
    Goal,
    /// Straight ahead of the start.
    Ahead,
    /// Centre on the target's path.
    OnPath,
    /// Anywhere in the region.
    Free,
}

impl Placement {
    fn letter(self) -> char {
        match self {
            Placement::Goal => 'g',
            Placement::Ahead => 'a',
            Placement::OnPath => 'p',
            Placement::Free => 'f',
        }
    }
}

/// What was drawn for one scenario: enough to describe it in a CSV row.
#[derive(Debug, Clone, PartialEq)]
pub struct Drawn {
    /// The scenario's own seed.
    pub seed: u64,
    /// Target shape.
    pub shape: Shape,
    /// Shape parameters, as `key=value` words (CSV-safe).
    pub target: String,
    /// Target speed [m/s].
    pub speed_m_s: f64,
    /// Obstacles: centre and radius.
    pub obstacles: Vec<Obstacle>,
    /// How each was placed.
    pub placements: Vec<Placement>,
    /// Static friction.
    pub mu: f64,
    /// Kinetic friction.
    pub mu_kinetic: f64,
    /// Desired pitch \[deg\].
    pub gamma_d_deg: f64,
    /// Initial heading \[deg\].
    pub heading_deg: f64,
    /// Initial pitch \[deg\].
    pub pitch_deg: f64,
    /// Least distance from the target's path to an obstacle's edge \[m\] (< 0: it passes through).
    pub path_clearance_m: f64,
    /// Distance from the target's final point to the nearest obstacle's edge \[m\].
    pub goal_clearance_m: f64,
}

impl Drawn {
    /// Obstacles as `y:z:r:placement` separated by spaces (CSV-safe).
    pub fn obstacles_text(&self) -> String {
        self.obstacles
            .iter()
            .zip(&self.placements)
            .map(|(o, p)| {
                format!(
                    "{}:{}:{}:{}",
                    o.centre[0],
                    o.centre[1],
                    o.radius_m,
                    p.letter()
                )
            })
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// A point or direction on the wall, [y, z].
pub type Vec2 = [f64; 2];

/// The unit heading d(b) = [-sin b, cos b] (0 = up the wall, positive towards -y).
pub fn heading(b: f64) -> Vec2 {
    [-b.sin(), b.cos()]
}

fn dist(a: Vec2, b: Vec2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The clearance of a point from the obstacles' edges \[m\] (+inf without obstacles).
pub fn clearance(obstacles: &[Obstacle], p: Vec2) -> f64 {
    obstacles
        .iter()
        .map(|o| dist(p, o.centre) - o.radius_m)
        .fold(f64::INFINITY, f64::min)
}

/// The target's run time: the scenario's duration less the start-up press \[s\].
fn target_time(s: &Scenario) -> f64 {
    (s.duration_s - s.controller.startup_press_s - s.controller.dt_s).max(0.0)
}

/// The target's final point (where it is at the last tick).
pub fn goal(s: &Scenario) -> Vec2 {
    let p = s.controller.trajectory.sample(target_time(s)).p;
    [p.x, p.y]
}

/// The least clearance of the target's path, sampled every 10 ms.
pub fn path_clearance(s: &Scenario) -> f64 {
    let t_end = target_time(s);
    let n = (t_end / 0.01).ceil() as usize;
    (0..=n)
        .map(|i| {
            let p = s
                .controller
                .trajectory
                .sample((i as f64 * 0.01).min(t_end))
                .p;
            clearance(&s.controller.obstacles, [p.x, p.y])
        })
        .fold(f64::INFINITY, f64::min)
}

/// Draws scenario `seed` on top of `base`: a pure function of (base, ranges, seed).
pub fn generate(base: &Scenario, ranges: &Ranges, seed: u64) -> (Scenario, Drawn) {
    let mut rng = Rng::new(seed);
    let mut s = base.clone();
    s.name = format!("sweep-{seed}");
    s.duration_s = ranges.duration_s;
    s.goal_tolerance_m = ranges.classify.goal_tolerance_m;
    let start = [base.initial.y, base.initial.z];

    // Friction: the plant's and the filter's.
    let mu = rng.uniform(ranges.wall.mu);
    let mu_kinetic = mu * rng.uniform(ranges.wall.mu_kinetic_ratio);
    s.plant.mu_static = mu;
    s.plant.mu_kinetic = mu_kinetic;
    s.controller.filter.mu = mu;
    let gamma_d_deg = rng.uniform(ranges.controller.gamma_d_deg);
    s.controller.gains.gamma_d = gamma_d_deg.to_radians();

    // The target.
    let t = &ranges.target;
    let speed = rng.uniform(t.speed_m_s);
    let pick = rng.unit() * (t.paper_weight + t.line_weight + t.waypoints_weight);
    let (shape, trajectory, target) = if pick < t.paper_weight {
        let a = rng.uniform(t.paper_amplitude_m);
        let w = rng.uniform(t.paper_omega_deg_s);
        let sw = rng.uniform(t.paper_switch_s);
        (
            Shape::Paper,
            Trajectory::Paper {
                amplitude_m: a,
                omega_rad_s: w.to_radians(),
                switch_s: sw,
                climb_m_s: speed,
            },
            format!("A={a} w_deg_s={w} switch_s={sw}"),
        )
    } else if pick < t.paper_weight + t.line_weight {
        let angle = rng.uniform(t.line_angle_deg);
        let d = heading(angle.to_radians());
        (
            Shape::Line,
            Trajectory::Line {
                start,
                velocity: [speed * d[0], speed * d[1]],
            },
            format!("angle_deg={angle}"),
        )
    } else {
        let count = rng.int(t.waypoint_count) as usize;
        let mut points = vec![start];
        let mut words = Vec::with_capacity(count);
        for _ in 0..count {
            let step = rng.uniform(t.waypoint_step_m);
            let angle = rng.uniform(t.waypoint_angle_deg);
            let d = heading(angle.to_radians());
            let last = points[points.len() - 1];
            let p = [last[0] + step * d[0], last[1] + step * d[1]];
            words.push(format!("{}:{}", p[0], p[1]));
            points.push(p);
        }
        // Ranges validation keeps count + 1 within MAX_WAYPOINTS and every value finite.
        let trajectory = Trajectory::waypoints(&points, speed).unwrap_or(Trajectory::Line {
            start,
            velocity: [0.0, 0.0],
        });
        (
            Shape::Waypoints,
            trajectory,
            format!("points={}", words.join("/")),
        )
    };
    s.controller.trajectory = trajectory;

    // The start: heading and pitch that grip at rest.
    let i = &ranges.initial;
    let grip_mu = mu * (1.0 - s.controller.filter.joint_grip_margin);
    let (mut heading_deg, mut pitch_deg) = (0.0, rng.uniform(i.pitch_deg));
    for _ in 0..i.max_draws {
        let (h, p) = (rng.uniform(i.heading_deg), rng.uniform(i.pitch_deg));
        if h.to_radians().tan().abs() <= grip_mu * p.to_radians().tan() {
            (heading_deg, pitch_deg) = (h, p);
            break;
        }
    }
    s.initial.beta = heading_deg.to_radians();
    s.initial.gamma = pitch_deg.to_radians();

    // The obstacles.
    let o = &ranges.obstacles;
    let goal_point = goal(&s);
    let t_end = target_time(&s);
    let ahead = heading(s.initial.beta);
    let n = rng.int(o.count) as usize;
    let mut obstacles = Vec::with_capacity(n);
    let mut placements = Vec::with_capacity(n);
    for _ in 0..n {
        // A few tries at an obstacle that leaves the start clear; then it is left out.
        for _ in 0..100 {
            let r = rng.uniform(o.radius_m);
            let u = rng.unit();
            let (placement, centre) = if u < o.goal_probability {
                (Placement::Goal, goal_point)
            } else if u < o.goal_probability + o.ahead_probability {
                let gap = rng.uniform(o.ahead_gap_m);
                let c = [
                    start[0] + (gap + r) * ahead[0],
                    start[1] + (gap + r) * ahead[1],
                ];
                (Placement::Ahead, c)
            } else if u < o.goal_probability + o.ahead_probability + o.on_path_probability {
                let p = trajectory.sample(rng.uniform(o.on_path_time) * t_end).p;
                (Placement::OnPath, [p.x, p.y])
            } else {
                (
                    Placement::Free,
                    [rng.uniform(o.region_y_m), rng.uniform(o.region_z_m)],
                )
            };
            if dist(centre, start) - r >= o.start_clearance_m {
                obstacles.push(Obstacle {
                    centre,
                    radius_m: r,
                });
                placements.push(placement);
                break;
            }
        }
    }
    s.controller.obstacles = obstacles.clone();

    let drawn = Drawn {
        seed,
        shape,
        target,
        speed_m_s: speed,
        obstacles,
        placements,
        mu,
        mu_kinetic,
        gamma_d_deg,
        heading_deg,
        pitch_deg,
        path_clearance_m: path_clearance(&s),
        goal_clearance_m: clearance(&s.controller.obstacles, goal_point),
    };
    (s, drawn)
}
