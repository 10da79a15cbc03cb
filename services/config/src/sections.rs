//! The schema of a scenario file: one table per section, each key once, with its type, unit,
//! default, range and meaning. The loader, `gecko check-config --explain` and docs/config.md
//! all read these tables (`[mavlink]`'s is in `mavlink.rs`, beside its types).

use gecko_control::PlannerParams;

use crate::schema::{k, Default as D, KeySpec, Kind, Range as R, SectionSpec};

const F: Kind = Kind::Float;
const I: Kind = Kind::Int;
const B: Kind = Kind::Bool;
const T: Kind = Kind::Text;
const F2: Kind = Kind::Floats(2);
const F3: Kind = Kind::Floats(3);
const F4: Kind = Kind::Floats(4);

/// A section that is one plain table.
const fn table(
    name: &'static str,
    required: bool,
    meaning: &'static str,
    keys: &'static [KeySpec],
) -> SectionSpec {
    SectionSpec {
        name,
        variant: None,
        required,
        array: false,
        meaning,
        keys,
    }
}

/// The keys outside any table.
#[rustfmt::skip]
pub const TOP: SectionSpec = table("", true, "The scenario's name, the file it extends, and an obstacle map.", &[
    k("name", T, "", D::Absent, R::Any,
      "The scenario's name in reports; none: the file's stem. Not inherited through `extends`."),
    k("extends", T, "", D::Absent, R::Syntax("a file path, relative to this file's directory"),
      "A base config: this file lists only what differs. Tables merge key by key, arrays \
       replace, a table whose `kind` differs replaces; chains work, cycles are errors."),
    k("obstacles_file", T, "", D::Absent, R::Syntax("a file path, relative to the directory of the file that sets it"),
      "More obstacles from a map: `.toml` with `[[obstacles]]` tables as inline, or `.csv` with the \
       header `centre_y_m,centre_z_m,radius_m` and one obstacle a line (`#` comments); a regular \
       file of at most 16 MiB. Added after the inline `[[obstacles]]`."),
]);

/// `[model]`.
#[rustfmt::skip]
pub const MODEL: SectionSpec = table("model", true, "The drone's rigid body.", &[
    k("mass_kg", F, "kg", D::Required, R::Positive, "m, the drone's mass."),
    k("inertia_kg_m2", F3, "kg m^2", D::Required, R::Positive,
      "J = diag(J1, J2, J3), the principal moments of inertia."),
    k("gravity_m_s2", F, "m/s^2", D::Required, R::Positive, "g."),
]);

/// `[wall]`.
#[rustfmt::skip]
pub const WALL: SectionSpec = table("wall", true, "The wall's friction (the plant's truth; the filter assumes `filter.mu_assumed`).", &[
    k("mu_static", F, "", D::Required, R::Positive, "mu, static friction of the wheels on the wall."),
    k("mu_kinetic", F, "", D::Required, R::NonNegative,
      "Kinetic friction once sliding; at most `wall.mu_static`."),
    k("area_m", F4, "m", D::Floats(&[-100.0, 100.0, -100.0, 100.0]), R::Any,
      "The wall's working area [y_min, y_max, z_min, z_max]: the controller refuses a state \
       outside it (and the start must be inside)."),
]);

/// `[controller]`.
#[rustfmt::skip]
pub const CONTROLLER: SectionSpec = table("controller", true, "The tracking controller's gains and rate.", &[
    k("k3", F, "1/s", D::Required, R::Positive, "Velocity feedback gain (paper (3.5))."),
    k("kp", F2, "", D::Required, R::Positive, "K_p on [y, z] (paper (10))."),
    k("k_r", F, "", D::Required, R::Positive, "Heading-reference gain (paper (13))."),
    k("k_beta", F, "", D::Required, R::Positive, "Heading gain (paper (13))."),
    k("kp_gamma", F, "", D::Required, R::Positive, "Pitch proportional gain (paper (9))."),
    k("kd_gamma", F, "", D::Required, R::Positive, "Pitch derivative gain (paper (9))."),
    k("gamma_d_deg", F, "deg", D::Required, R::Open(0.0, 90.0), "gamma_d, the desired pitch into the wall."),
    k("startup_press_s", F, "s", D::Float(0.0), R::NonNegative,
      "Hold position and heading this long at the start while pitching to gamma_d (at pitch 0 the \
       wall grips nothing); the target's clock starts after it."),
    k("rate_hz", F, "Hz", D::Float(1000.0), R::Open(0.0, 100_000.0),
      "The controller's tick rate; the plant steps at it, and the state arrives at it unless [mavlink] says otherwise."),
]);

/// `[filter]`.
#[rustfmt::skip]
pub const FILTER: SectionSpec = table("filter", false, "The safety filter between the controller and the actuators.", &[
    k("mode", T, "", D::Text("joint"), R::OneOf(&["none", "paper", "joint"]),
      "\"joint\": gecko's joint QP (Clarabel); \"paper\": the printed cascade; \"none\": no filter."),
    k("obstacle_alphas", F3, "", D::Floats(&[8.0, 12.0, 6.0]), R::Positive,
      "[alpha1, alpha2, alpha3] of the obstacle ECBF; s^3 + a3 s^2 + a2 s + a1 should be Hurwitz \
       (a3 a2 > a1), or the loader warns."),
    k("slip_alphas", F2, "", D::Floats(&[20.0, 10.0]), R::Positive, "[alpha4, alpha5] of the slip ECBF."),
    k("slip_barrier", B, "", D::Bool(true), R::Any, "Keep the wheels gripping (the slip barrier)."),
    k("brake_when_degenerate", B, "", D::Bool(true), R::Any,
      "Where the obstacle barrier's g_x is 0 (at rest, or heading at the centre) brake along the \
       heading instead of passing the nominal input on."),
    k("mu_assumed", F, "", D::Absent, R::Positive, "The friction the filter assumes; none: `wall.mu_static`."),
]);

/// `[filter.joint]`.
#[rustfmt::skip]
pub const JOINT: SectionSpec = table("filter.joint", false, "The joint filter's bounds and QP weights (mode = \"joint\").", &[
    k("obstacle_margin_m", F, "m", D::Float(0.02), R::NonNegative, "Kept off each obstacle (the plant's truth uses the true radius)."),
    k("max_pitch_deg", F, "deg", D::Float(60.0), R::Open(0.0, 90.0), "The pitch stays in (0, max): thrust grows as 1/cos(pitch)."),
    k("grip_margin", F, "", D::Float(0.1), R::ClosedOpen(0.0, 1.0), "Keeps |lambda1| <= (1 - margin) mu lambda2: at the edge of grip any disturbance slides."),
    k("max_speed_m_s", F, "m/s", D::Float(0.35), R::Positive,
      "|V| along the heading, both ways; at 0.45-0.5 a turn at the pitch limit out-grips the wall."),
    k("max_jerk_m_s3", F, "m/s^3", D::Float(20.0), R::Positive, "a = V' changes by at most this: the thrust changes continuously."),
    k("heading_fraction", F, "", D::Float(0.8), R::OpenClosed(0.0, 1.0),
      "|tan(heading)| <= fraction mu (1 - grip_margin) tan(max_pitch): beyond, the drone cannot brake and still grip."),
    k("braking_reserve_m_s2", F, "m/s^2", D::Float(1.0), R::NonNegative,
      "The nominal pitch is at least the one that grips at rest while braking at this deceleration."),
    k("weight_tau_beta", F, "", D::Float(1.0), R::Positive, "QP weight of the heading torque's change."),
    k("weight_tau_gamma", F, "", D::Float(0.1), R::Positive, "QP weight of the pitch torque's change (pressing harder is cheap)."),
    k("weight_accel", F, "", D::Float(3e4), R::Positive, "QP weight of the thrust's change: it leaves the nominal only where a barrier needs it."),
    k("slack_weight", F, "", D::Float(1e6), R::Positive, "Quadratic penalty of each row's slack."),
    k("slack_linear_weight", F, "", D::Float(1e6), R::NonNegative, "Linear (exact) penalty of each row's slack: no slack while the barriers can hold."),
    k("max_iter", I, "", D::Int(50), R::IntsFrom(1), "The QP solver's iteration limit."),
    k("fast_path", B, "", D::Bool(true), R::Any, "Answer from the active-set fast path when it passes the KKT check, Clarabel otherwise (false: Clarabel on every solving tick)."),
    k("cull_obstacles", B, "", D::Bool(true), R::Any,
      "Only the obstacles that can bind this tick enter the QP, found through a grid (exact: the \
       QP's solution is unchanged; docs/joint-filter.md); false: every obstacle, every tick."),
]);

/// `[limits]`.
#[rustfmt::skip]
pub const LIMITS: SectionSpec = table("limits", false, "Actuator limits.", &[
    k("thrust_min_n", F, "N", D::Float(0.0), R::NonNegative, "Least thrust."),
    k("thrust_max_n", F, "N", D::Float(25.0), R::Positive, "Most thrust; above `limits.thrust_min_n`."),
    k("torque_max_nm", F3, "N m", D::Floats(&[0.5, 0.5, 0.5]), R::Positive,
      "Largest |torque| about each body axis."),
]);

/// `[[obstacles]]`: one table per obstacle.
#[rustfmt::skip]
pub const OBSTACLE: SectionSpec = SectionSpec {
    name: "obstacles",
    variant: None,
    required: false,
    array: true,
    meaning: "Circular obstacles on the wall, one table each (none: no obstacle; `obstacles = []` \
              removes a base's).",
    keys: &[
        k("centre_m", F2, "m", D::Required, R::Any, "[y_c, z_c], the centre on the wall."),
        k("radius_m", F, "m", D::Required, R::Positive, "r."),
    ],
};

/// `[initial]`.
#[rustfmt::skip]
pub const INITIAL: SectionSpec = table("initial", false, "The initial state.", &[
    k("position_m", F2, "m", D::Floats(&[0.0, 0.0]), R::Any, "[y, z] on the wall."),
    k("heading_deg", F, "deg", D::Float(0.0), R::Open(-180.0, 180.0), "beta: 0 is straight up the wall."),
    k("pitch_deg", F, "deg", D::Float(0.0), R::Open(-90.0, 90.0), "gamma: pitch into the wall."),
    k("speed_m_s", F, "m/s", D::Float(0.0), R::Any, "V along the heading."),
]);

/// `[trajectory]`'s own key.
#[rustfmt::skip]
pub const TRAJECTORY: SectionSpec = table("trajectory", true, "The target the drone tracks; its other keys depend on `kind`.", &[
    k("kind", T, "", D::Required, R::OneOf(&["paper", "line", "waypoints"]), "The target's shape."),
]);

/// A `[trajectory]` of one kind.
const fn trajectory(
    variant: &'static str,
    meaning: &'static str,
    keys: &'static [KeySpec],
) -> SectionSpec {
    SectionSpec {
        name: "trajectory",
        variant: Some(variant),
        required: false,
        array: false,
        meaning,
        keys,
    }
}

/// `[trajectory] kind = "paper"`.
#[rustfmt::skip]
pub const TRAJECTORY_PAPER: SectionSpec = trajectory("paper", "y_d = A sin(omega t) until switch_s, then held; z_d = climb t.", &[
    k("amplitude_m", F, "m", D::Required, R::Any, "A."),
    k("omega_deg_s", F, "deg/s", D::Required, R::Positive, "omega."),
    k("switch_s", F, "s", D::Required, R::NonNegative, "When y_d stops."),
    k("climb_m_s", F, "m/s", D::Required, R::Any, "The climb rate."),
]);

/// `[trajectory] kind = "line"`.
#[rustfmt::skip]
pub const TRAJECTORY_LINE: SectionSpec = trajectory("line", "A straight line at constant velocity.", &[
    k("start_m", F2, "m", D::Required, R::Any, "[y, z] at t = 0."),
    k("velocity_m_s", F2, "m/s", D::Required, R::Any, "[y', z']."),
]);

/// `[trajectory] kind = "waypoints"`.
#[rustfmt::skip]
pub const TRAJECTORY_WAYPOINTS: SectionSpec = trajectory("waypoints", "Straight segments through the points, at rest at each.", &[
    k("points_m", Kind::Points, "m", D::Required, R::Any,
      "2 to 8 points [y, z] (gecko_control::trajectory::MAX_WAYPOINTS), the first the start."),
    k("speed_m_s", F, "m/s", D::Required, R::Positive, "The peak speed of each segment."),
]);

/// `[sim]`.
#[rustfmt::skip]
pub const SIM: SectionSpec = table("sim", false, "The simulated run: its length, the goal, divergence.", &[
    k("duration_s", F, "s", D::Float(20.0), R::Positive, "Simulated time; the target's end point at this time is the goal."),
    k("goal_time_factor", F, "", D::Float(2.0), R::Closed(1.0, 100.0),
      "A run that has not reached the goal by duration_s goes on to this factor times it (1: it ends at duration_s, goal or not)."),
    k("goal_tolerance_m", F, "m", D::Float(0.05), R::Positive, "Within this of the goal it counts as reached."),
    k("substeps", I, "", D::Int(1), R::IntsFrom(1), "Plant integration steps per controller tick."),
    k("max_speed_m_s", F, "m/s", D::Float(20.0), R::Positive, "Faster than this: diverged."),
    k("max_rate_rad_s", F, "rad/s", D::Float(100.0), R::Positive, "A body rate above this: diverged."),
    k("max_distance_m", F, "m", D::Float(100.0), R::Positive, "Farther than this from the start: diverged."),
]);

/// `[realtime]`.
#[rustfmt::skip]
pub const REALTIME: SectionSpec = table("realtime", false, "The processes' watchdogs and scheduling (`gecko run`; `gecko sim` ignores it).", &[
    k("stale_state_ms", F, "ms", D::Float(5.0), R::Positive,
      "Controller: the newest state older than this -> failsafe hold."),
    k("stale_command_ms", F, "ms", D::Float(5.0), R::Positive,
      "Plant: the newest command older than this -> hold."),
    k("deadline_miss_us", F, "us", D::Float(500.0), R::Positive,
      "A tick starting later than this after its deadline is a miss."),
    k("compute_budget_us", F, "us", D::Float(500.0), R::Positive,
      "A tick computing longer than this is over budget."),
    k("failsafe_after_misses", I, "", D::Int(10), R::IntsFrom(1),
      "This many consecutive misses -> failsafe."),
    k("health_hz", F, "Hz", D::Float(10.0), R::Open(0.0, 1000.0), "Rate of the health messages."),
    k("sched_fifo_priority", I, "", D::Int(0), R::Ints(0, 99),
      "0: the default scheduler; 1..=99: SCHED_FIFO (needs CAP_SYS_NICE)."),
    k("cpu", I, "", D::Absent, R::IntsFrom(0),
      "Pin the loop's thread to this CPU; none: not pinned."),
    k("mlockall", B, "", D::Bool(false), R::Any, "Lock all memory before the loop."),
    k("trigger", T, "", D::Text("state"), R::OneOf(&["state", "clock"]),
      "Controller: tick as soon as a new state arrives, with a period's deadline as the watchdog \
       (\"state\"), or on its own clock, one tick per period (\"clock\")."),
    k("spin_us", F, "us", D::Float(100.0), R::NonNegative,
      "Poll without sleeping from this long before an expected input (the controller's next \
       state, the plant's command) until this long after it; 0: sleep between polls."),
    k("spin_late_us", F, "us", D::Float(400.0), R::NonNegative,
      "When the expected input is late, go on polling without sleeping until this long after \
       it was expected (at least spin_us; with spin_us 0, never): the CPU of a late input, \
       spent only while it is late, instead of a poll and a sleep that ends late."),
]);

const P: PlannerParams = PlannerParams::DEFAULT;

/// `[planner]`.
#[rustfmt::skip]
pub const PLANNER: SectionSpec = table("planner", false, "The reference planner: detours and switchbacks to the goal.", &[
    k("enabled", B, "", D::Bool(P.enabled), R::Any, "Plan a reference (false: track the target as it is, as the paper does)."),
    k("resolution_m", F, "m", D::Float(P.resolution_m), R::Open(0.005, 1.0), "The search lattice's cell."),
    k("clearance_m", F, "m", D::Float(P.clearance_m), R::NonNegative, "Kept beyond the filter's obstacle margin where there is room."),
    k("cone_fraction", F, "", D::Float(P.cone_fraction), R::OpenClosed(0.0, 1.0),
      "The planner's cone is this fraction of the joint filter's heading bound (beyond it the filter turns the drone back)."),
    k("speed_m_s", F, "m/s", D::Float(P.speed_m_s), R::Positive, "Cruise speed of the legs; at most `filter.joint.max_speed_m_s`."),
    k("accel_m_s2", F, "m/s^2", D::Float(P.accel_m_s2), R::Positive, "Peak acceleration of the legs' ramps."),
    k("cusp_cost_m", F, "m", D::Float(P.cusp_cost_m), R::NonNegative, "A reversal (forwards up <-> backwards down) costs the search this much length."),
    k("cusp_dwell_s", F, "s", D::Float(P.cusp_dwell_s), R::NonNegative, "Rest at a reversal while the heading turns."),
    k("stall_s", F, "s", D::Float(P.stall_s), R::Positive, "At rest this long away from goal and reference: re-plan."),
    k("off_reference_m", F, "m", D::Float(P.off_reference_m), R::Positive, "This far off the reference: re-plan."),
    k("adopt_after_ticks", I, "", D::Int(P.adopt_after_ticks as i64), R::IntsFrom(0),
      "A plan is adopted this many ticks after it was asked for (lockstep: exactly)."),
]);

/// Every section, in the order of the docs and `--explain`.
pub const ALL: &[&SectionSpec] = &[
    &TOP,
    &MODEL,
    &WALL,
    &CONTROLLER,
    &FILTER,
    &JOINT,
    &LIMITS,
    &OBSTACLE,
    &INITIAL,
    &TRAJECTORY,
    &TRAJECTORY_PAPER,
    &TRAJECTORY_LINE,
    &TRAJECTORY_WAYPOINTS,
    &SIM,
    &REALTIME,
    &PLANNER,
    &crate::mavlink::MAVLINK,
];

/// The names of the sections directly under `parent` (`""`: the top level).
pub fn children(parent: &str) -> Vec<&'static str> {
    let mut out: Vec<&'static str> = Vec::new();
    for s in ALL {
        let child = match (parent, s.name.rsplit_once('.')) {
            (_, _) if s.name.is_empty() => continue,
            ("", None) => s.name,
            (p, Some((head, tail))) if head == p => tail,
            _ => continue,
        };
        if !out.contains(&child) {
            out.push(child);
        }
    }
    out
}
