//! gecko's planner: turns the target into a [`Reference`] the drone can follow.
//!
//! The joint ECBF-QP keeps the drone safe by braking and turning away, and left alone it
//! stops at the first obstacle or at its heading bound (the CBF-QP deadlock). The planner
//! looks further ahead, off the tick:
//!
//! * **Where the target can be followed** (its point keeps the wanted clearance, its
//!   direction is inside the grip cone, its speed below the filter's limit) the reference
//!   is the target itself.
//! * **Where it cannot**, the reference leaves the target before the trouble and takes a path
//!   found by Dijkstra over a lattice ([`lattice`]) whose every move points inside the grip
//!   cone (`cone_fraction` of the joint filter's heading bound, up forwards or down
//!   backwards with the nose up), blocked inside the filter's obstacle margin and penalised
//!   inside the wanted clearance; a reversal costs `cusp_cost_m`, so a goal beside or below
//!   the drone is reached by a few long switchbacks, like a mountain road.
//!   The lattice path is shortened into straight legs (each checked against the obstacles
//!   exactly, through [`index`], and inside the cone), and each leg is driven rest to rest
//!   with smooth ramps.
//! * **Re-timed**: the reference meets the target at the earliest point of its final
//!   followable stretch that the legs reach before the target does, waits there, and follows
//!   the target from then on. If no such point exists (a line faster sideways than the cone
//!   allows), the legs go to the goal and [`Plan::on_time`] says the target was not tracked
//!   in time.
//! * **Honest**: a goal inside an obstacle's margin, enclosed by obstacles, or with no
//!   grip-feasible path is [`Unreachable`], with the reason; the reference is then the target
//!   and the filter keeps the drone safe.
//!
//! [`pilot::Pilot`] runs the controller with a plan, detects stalls and re-plans on a worker
//! thread, so that planning never makes a tick wait.
//!
//! Pure: no I/O, no clock. [`plan`] allocates (the lattice, the legs); sampling the
//! reference on the tick does not.

pub mod index;
pub mod lattice;
mod legs;
pub mod pilot;

use legs::*;

use gecko_control::filter::max_heading;
use gecko_control::reference::{LegProfile, Piece, Reference};
use gecko_control::{ControllerParams, PlannerParams};

use index::ObstacleIndex;
use lattice::{Lattice, Sense};

pub use pilot::Pilot;

/// Why the planner says a goal cannot be reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unreachable {
    /// The goal lies inside an obstacle grown by the filter's margin.
    GoalInMargin,
    /// No path at all leads from the drone to the goal between the obstacles.
    Enclosed,
    /// Paths exist, but none whose every direction is inside the grip cone at this mu.
    NoGripPath,
    /// The goal lies outside the wall's working area (`wall.area_m`) less the margin.
    OutsideArea,
}

impl Unreachable {
    /// The words in summary.json and the sweep's outputs.
    pub fn reason(self) -> &'static str {
        match self {
            Unreachable::GoalInMargin => "goal inside an obstacle's margin",
            Unreachable::Enclosed => "goal enclosed by obstacles",
            Unreachable::NoGripPath => "no grip-feasible heading at this mu",
            Unreachable::OutsideArea => "goal outside the wall's working area",
        }
    }
}

/// A plan and what the planner found out.
#[derive(Debug, Clone)]
pub struct Plan {
    /// What the controller follows.
    pub reference: Reference,
    /// `None`: the goal can be reached.
    pub unreachable: Option<Unreachable>,
    /// The reference follows the target at the target's own time from the join on (false:
    /// the target cannot be tracked in time, the legs go to the goal as fast as they can).
    pub on_time: bool,
    /// When the reference is at the goal and stays (trajectory clock) \[s\].
    pub arrival_s: f64,
    /// Straight legs in the plan.
    pub legs: usize,
    /// Reversals (forwards up <-> backwards down) in the plan.
    pub cusps: usize,
    /// Length of the legs \[m\].
    pub length_m: f64,
    /// The legs' corners [y, z], from the departure to the join (empty: the target alone).
    pub path: Vec<[f64; 2]>,
    /// For an unreachable goal: where the reference takes the drone instead and holds it
    /// (`None`: the goal is reachable, or the planner found no safe point to go to).
    pub fallback: Option<Fallback>,
}

/// Where a plan for an unreachable goal takes the drone: the point nearest the goal that it
/// can drive to from where it is and stay at, inside the working area and off every margin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fallback {
    /// The point [y, z] \[m\] (a lattice cell's centre, or the drone's own position when no
    /// cell is nearer the goal).
    pub point: [f64; 2],
    /// Its distance from the goal \[m\].
    pub distance_m: f64,
}

impl Plan {
    /// Whether the goal can be reached.
    pub fn reachable(&self) -> bool {
        self.unreachable.is_none()
    }
}

/// Where and when a plan starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Start {
    /// The drone's position [y, z] \[m\].
    pub position: [f64; 2],
    /// Trajectory time \[s\] (the run's time less the start-up press).
    pub t: f64,
}

/// The target is on the drone when it is this near \[m\].
const ON_TARGET_M: f64 = 0.05;
/// The target is checked every this \[s\].
const SAMPLE_S: f64 = 0.05;
/// The target's speed may use this fraction of the filter's speed limit.
const SPEED_FRACTION: f64 = 0.9;
/// The lattice covers the start, the goal and the target between, and this much around \[m\].
const PAD_M: f64 = 1.0;
/// A leg replaces at most this many lattice steps (so the shortening's cost does not grow
/// with the square of the path).
const SHORTCUT_REACH: usize = 80;
/// At most this many cells; beyond, the cell grows.
const MAX_CELLS: usize = 400_000;

/// The planner's geometry for one controller config.
struct Geometry<'a> {
    params: &'a ControllerParams,
    planner: PlannerParams,
    tan_cone: f64,
    margin: f64,
    soft: f64,
    index: ObstacleIndex,
}

impl<'a> Geometry<'a> {
    fn new(params: &'a ControllerParams) -> Self {
        let planner = params.planner;
        let cone = max_heading(&params.filter) * planner.cone_fraction;
        let margin = params.filter.joint_margin_m;
        let soft = margin + planner.clearance_m;
        Geometry {
            params,
            planner,
            tan_cone: cone.tan(),
            margin,
            soft,
            // Every question asked of it compares against at most `soft`.
            index: ObstacleIndex::new(&params.obstacles, soft + 0.1),
        }
    }

    /// The wall's working area less the margin, as its corners (lo, hi) [y, z] \[m\]: where
    /// a plan may go.
    fn area(&self) -> ([f64; 2], [f64; 2]) {
        let [y0, y1, z0, z1] = self.planner.area_m;
        let m = self.margin;
        ([y0 + m, z0 + m], [y1 - m, z1 - m])
    }

    /// Whether `p` is inside the wall's working area by at least the margin.
    fn in_area(&self, p: [f64; 2]) -> bool {
        let (lo, hi) = self.area();
        (lo[0]..=hi[0]).contains(&p[0]) && (lo[1]..=hi[1]).contains(&p[1])
    }

    /// Whether the target can be followed at trajectory time `t`: (clear of the obstacles
    /// and inside the working area, inside the cone and the speed limit).
    fn followable(&self, reference: &Reference, t: f64) -> (bool, bool) {
        let s = reference.target(t);
        let p = [s.p.x, s.p.y];
        let clear = self.index.clearance(p) >= self.soft && self.in_area(p);
        let speed = s.v.norm();
        let drivable = speed <= SPEED_FRACTION * self.params.filter.max_speed_m_s
            && (speed < 1e-3 || s.v.x.abs() <= self.tan_cone * s.v.y.abs());
        (clear, drivable)
    }

    /// A straight move from a to b is inside the cone in the sense of its rise.
    fn in_cone(&self, a: [f64; 2], b: [f64; 2]) -> bool {
        (b[0] - a[0]).abs() <= self.tan_cone * (b[1] - a[1]).abs() + 1e-9
    }
}

/// Plans the reference from `start` for the controller `params` (obstacles, target, filter,
/// `[planner]`), the goal being the target at `goal_time_s` (trajectory clock).
pub fn plan(params: &ControllerParams, start: Start, goal_time_s: f64) -> Plan {
    let g = Geometry::new(params);
    let follow = Reference::follow(params.trajectory, goal_time_s);
    let goal_s = follow.target(goal_time_s);
    let goal = [goal_s.p.x, goal_s.p.y];
    let target_only = |on_time: bool| Plan {
        reference: follow.clone(),
        unreachable: None,
        on_time,
        arrival_s: goal_time_s,
        legs: 0,
        cusps: 0,
        length_m: 0.0,
        path: Vec::new(),
        fallback: None,
    };
    if !g.in_area(goal) {
        return fallback(&g, &follow, start, goal, Unreachable::OutsideArea);
    }
    if g.index.clearance(goal) < g.margin {
        return fallback(&g, &follow, start, goal, Unreachable::GoalInMargin);
    }

    // The target, sampled from the start on.
    let t0 = start.t.min(goal_time_s);
    let n = (((goal_time_s - t0) / SAMPLE_S).ceil() as usize).max(1);
    let times: Vec<f64> = (0..=n)
        .map(|k| (t0 + k as f64 * SAMPLE_S).min(goal_time_s))
        .collect();
    let checks: Vec<(bool, bool)> = times.iter().map(|&t| g.followable(&follow, t)).collect();
    let ok: Vec<bool> = checks.iter().map(|&(c, d)| c && d).collect();
    // The target's own motion fits the cone and the speed limit everywhere (where it does
    // not, it cannot be tracked in time whatever the obstacles).
    let drivable = checks.iter().all(|&(_, d)| d);
    let at_start = follow.target(t0);
    let on_target =
        (at_start.p.x - start.position[0]).hypot(at_start.p.y - start.position[1]) <= ON_TARGET_M;
    let first_bad = ok.iter().position(|&o| !o);
    if on_target && first_bad.is_none() {
        return target_only(true);
    }

    // The final followable stretch: the earliest sample from which every later one is.
    let tail = ok.iter().rposition(|&o| !o).map_or(0, |k| k + 1);
    let ctx = Context {
        g: &g,
        follow: &follow,
        times: &times,
        tail,
        goal,
        goal_time_s,
    };
    // Where the reference leaves the target (or the drone, if it is not on the target): a
    // few lead times before the first unfollowable point, the best plan wins (an earlier
    // departure has more room to move sideways inside the cone).
    let departures: Vec<(f64, [f64; 2])> = match (on_target, first_bad) {
        (true, Some(k)) => {
            let mut ds: Vec<(f64, [f64; 2])> = Vec::new();
            for lead in LEADS_S {
                let t = (times[k] - lead).max(t0);
                if ds.iter().all(|d| (d.0 - t).abs() > 0.3) {
                    let s = follow.target(t);
                    ds.push((t, [s.p.x, s.p.y]));
                }
            }
            ds
        }
        _ => vec![(start.t, start.position)],
    };
    let lattice = lattice_for(&ctx, &departures);
    let mut best: Option<Candidate> = None;
    let mut verdict = None;
    for (t_dep, dep) in departures {
        match candidate(&ctx, &lattice, t_dep, dep) {
            Ok(c) => {
                if best.as_ref().is_none_or(|b| c.better_than(b)) {
                    best = Some(c);
                }
            }
            Err(why) => {
                verdict.get_or_insert(why);
            }
        }
    }
    let Some(Candidate {
        t_dep,
        dep,
        t_join,
        legs,
        on_time: joined,
    }) = best
    else {
        let why = verdict.unwrap_or(Unreachable::NoGripPath);
        return fallback(&g, &follow, start, goal, why);
    };
    let on_time = joined && drivable;

    // The pieces: follow up to the departure, the legs, wait at the join, follow again.
    let mut pieces = Vec::new();
    if t_dep > start.t {
        pieces.push(Piece::Follow { t0: start.t });
    }
    let driven = drive(&g, &legs, t_dep, dep, &mut pieces);
    let (t, cusps, length_m, path) = (driven.t_end, driven.cusps, driven.length_m, driven.path);
    pieces.push(Piece::Hold {
        t0: t,
        at: driven.end,
    });
    pieces.push(Piece::Follow { t0: t_join.max(t) });
    let arrival_s = if joined {
        goal_time_s
    } else {
        t.max(goal_time_s)
    };
    Plan {
        reference: Reference::new(pieces, params.trajectory, goal_time_s),
        unreachable: None,
        on_time,
        arrival_s,
        legs: legs.len(),
        cusps,
        length_m,
        path,
        fallback: None,
    }
}

/// Legs driven from `dep` at `t_dep`: when they end, where, and what they are.
struct Driven {
    t_end: f64,
    end: [f64; 2],
    cusps: usize,
    length_m: f64,
    path: Vec<[f64; 2]>,
}

/// Appends the legs' pieces (each with its speed profile and the dwell after it) to `pieces`.
fn drive(
    g: &Geometry<'_>,
    legs: &[Leg],
    t_dep: f64,
    dep: [f64; 2],
    pieces: &mut Vec<Piece>,
) -> Driven {
    let mut t = t_dep;
    let mut path = vec![dep];
    let mut cusps = 0;
    let mut length_m = 0.0;
    for (i, (leg, &profile)) in legs.iter().zip(&profiles(g, legs)).enumerate() {
        if i > 0 && leg.sense != legs[i - 1].sense {
            cusps += 1;
        }
        pieces.push(Piece::Leg {
            t0: t,
            from: leg.from,
            to: leg.to,
            profile,
        });
        t += profile.duration_s() + leg_dwell(g, legs, i);
        length_m += leg.length();
        path.push(leg.to);
    }
    Driven {
        t_end: t,
        end: legs.last().map_or(dep, |l| l.to),
        cusps,
        length_m,
        path,
    }
}

/// The plan for a goal that cannot be reached (`why`): to the point nearest the goal that the
/// drone can drive to from `start` and stay at (inside the working area less the margin, off
/// every obstacle's margin: a cell of the lattice that the search from the drone reaches),
/// then held there. Without such a cell nearer the goal than the drone, it holds where it is.
fn fallback(
    g: &Geometry<'_>,
    follow: &Reference,
    start: Start,
    goal: [f64; 2],
    why: Unreachable,
) -> Plan {
    let goal_time_s = follow.goal_time_s();
    let (area_lo, area_hi) = g.area();
    // The nearest point of the working area: the search is aimed there.
    let aim = [
        goal[0].clamp(area_lo[0], area_hi[0].max(area_lo[0])),
        goal[1].clamp(area_lo[1], area_hi[1].max(area_lo[1])),
    ];
    let dist = |p: [f64; 2]| (p[0] - goal[0]).hypot(p[1] - goal[1]);
    let safe = |p: [f64; 2]| g.in_area(p) && g.index.clearance(p) >= g.margin;
    let ctx = Context {
        g,
        follow,
        times: &[],
        tail: 0,
        goal: aim,
        goal_time_s,
    };
    let lattice = lattice_for(&ctx, &[(start.t, start.position)]);
    let mut legs = Vec::new();
    if let Some(dep_cell) = lattice.cell_of(start.position) {
        let aim_cell = lattice.nearest_cell(aim);
        // A* towards the aim: where the aim's cell is reachable it is settled (and it is the
        // nearest); where it is not, the search settles every cell the drone can reach.
        let mut field = lattice.search(dep_cell, aim_cell);
        let best = (0..lattice.cells())
            .filter(|&c| field.cost_m(c).is_some() && safe(lattice.centre(c)))
            .min_by(|&a, &b| dist(lattice.centre(a)).total_cmp(&dist(lattice.centre(b))));
        if let Some(cell) = best.filter(|&c| dist(lattice.centre(c)) < dist(start.position)) {
            // Into the point along a straight vertical leg where one fits, as into a goal:
            // the drone's sideways error settles on it.
            let point = lattice.centre(cell);
            legs = approach(g, &lattice, &mut field, dep_cell, start.position, point)
                .or_else(|| legs_to(g, &lattice, &field, cell))
                .unwrap_or_default();
        }
    }
    let mut pieces = Vec::new();
    let driven = drive(g, &legs, start.t, start.position, &mut pieces);
    pieces.push(Piece::Hold {
        t0: driven.t_end,
        at: driven.end,
    });
    let fallback = safe(driven.end).then(|| Fallback {
        point: driven.end,
        distance_m: dist(driven.end),
    });
    Plan {
        reference: Reference::new(pieces, g.params.trajectory, goal_time_s),
        unreachable: Some(why),
        on_time: false,
        arrival_s: driven.t_end,
        legs: legs.len(),
        cusps: driven.cusps,
        length_m: driven.length_m,
        path: driven.path,
        fallback,
    }
}

/// Lead times tried before the first unfollowable point \[s\] (the last: from the start).
const LEADS_S: [f64; 3] = [1.5, 4.0, f64::INFINITY];

/// What every departure's search shares.
struct Context<'a> {
    g: &'a Geometry<'a>,
    follow: &'a Reference,
    times: &'a [f64],
    tail: usize,
    goal: [f64; 2],
    goal_time_s: f64,
}

/// The legs from one departure, and where they meet the target.
struct Candidate {
    t_dep: f64,
    dep: [f64; 2],
    t_join: f64,
    legs: Vec<Leg>,
    on_time: bool,
}

impl Candidate {
    fn better_than(&self, other: &Candidate) -> bool {
        match (self.on_time, other.on_time) {
            (true, false) => true,
            (false, true) => false,
            // The earlier join; on a tie (within a tick), the later departure.
            _ if (self.t_join - other.t_join).abs() > 1e-3 => self.t_join < other.t_join,
            _ => self.t_dep > other.t_dep,
        }
    }
}

/// The lattice over what plans from `departures` can touch: the departures, the goal and the
/// target after the earliest departure, with [`PAD_M`] around, grown once to hold every
/// obstacle that reaches into it.
fn lattice_for(ctx: &Context<'_>, departures: &[(f64, [f64; 2])]) -> Lattice {
    let (g, follow, times, goal) = (ctx.g, ctx.follow, ctx.times, ctx.goal);
    let t_first = departures.iter().map(|d| d.0).fold(f64::INFINITY, f64::min);
    let (mut lo, mut hi) = (goal, goal);
    for &(_, p) in departures {
        lo = [lo[0].min(p[0]), lo[1].min(p[1])];
        hi = [hi[0].max(p[0]), hi[1].max(p[1])];
    }
    for &t in times.iter().filter(|&&t| t >= t_first) {
        let s = follow.target(t);
        lo = [lo[0].min(s.p.x), lo[1].min(s.p.y)];
        hi = [hi[0].max(s.p.x), hi[1].max(s.p.y)];
    }
    let pad = PAD_M + g.soft;
    let (mut lo, mut hi) = ([lo[0] - pad, lo[1] - pad], [hi[0] + pad, hi[1] + pad]);
    // Room for one reversal: moving |dy| sideways inside the cone takes |dy| / tan(cone) of
    // rise and fall, so a path with a single reversal climbs (or drops) half of what the
    // straight rise |dz| does not cover beyond the higher (lower) end. Without it the box
    // would force extra reversals, each a stop, a dwell and a turn.
    for &(_, p) in departures {
        let (dy, dz) = ((goal[0] - p[0]).abs(), (goal[1] - p[1]).abs());
        let extra = ((dy / g.tan_cone.max(1e-3) - dz) / 2.0).max(0.0);
        hi[1] = hi[1].max(p[1].max(goal[1]) + extra + pad);
        lo[1] = lo[1].min(p[1].min(goal[1]) - extra - pad);
    }
    // Obstacles that reach into the box grow it (once), so that a path around them fits.
    let (box_lo, box_hi) = (lo, hi);
    for o in g.params.obstacles.iter() {
        let r = o.radius_m + g.soft + 0.3;
        let touches = o.centre[0] + o.radius_m > box_lo[0]
            && o.centre[0] - o.radius_m < box_hi[0]
            && o.centre[1] + o.radius_m > box_lo[1]
            && o.centre[1] - o.radius_m < box_hi[1];
        if touches {
            for k in 0..2 {
                lo[k] = lo[k].min(o.centre[k] - r);
                hi[k] = hi[k].max(o.centre[k] + r);
            }
        }
    }
    // Never beyond the working area (less the margin): no path leaves it.
    let (area_lo, area_hi) = g.area();
    let (lo, hi) = (
        [lo[0].max(area_lo[0]), lo[1].max(area_lo[1])],
        [hi[0].min(area_hi[0]), hi[1].min(area_hi[1])],
    );
    let mut h = g.planner.resolution_m;
    while ((hi[0] - lo[0]) / h) * ((hi[1] - lo[1]) / h) > MAX_CELLS as f64 {
        h *= 1.5;
    }
    // The last row and column of cells may lie up to a cell beyond `hi`.
    let hi = [hi[0].min(area_hi[0] - h), hi[1].min(area_hi[1] - h)];
    Lattice::new(
        &g.index,
        lo,
        hi,
        h,
        g.tan_cone,
        g.margin,
        g.soft,
        g.planner.cusp_cost_m,
    )
}

/// The search from `dep` at `t_dep`, and the legs to the earliest point of the target's
/// final stretch that they reach before the target does (or to the goal, late).
fn candidate(
    ctx: &Context<'_>,
    lattice: &Lattice,
    t_dep: f64,
    dep: [f64; 2],
) -> Result<Candidate, Unreachable> {
    let (g, follow, times, goal) = (ctx.g, ctx.follow, ctx.times, ctx.goal);
    let (Some(dep_cell), Some(goal_cell)) = (lattice.cell_of(dep), lattice.cell_of(goal)) else {
        return Err(Unreachable::Enclosed);
    };
    let mut field = lattice.search(dep_cell, goal_cell);
    // The goal's cell, or a reachable neighbour when the grid cell sits in the margin.
    let Some(goal_node) = reachable_near(lattice, &field, goal) else {
        return Err(if lattice.connected(dep_cell, goal_cell) {
            Unreachable::NoGripPath
        } else {
            Unreachable::Enclosed
        });
    };
    let speed = g.planner.speed_m_s;
    let mut k = ctx.tail.max(times.partition_point(|&t| t < t_dep));
    let mut tried = 0;
    while k < times.len() && tried < 10 {
        let t_join = times[k];
        let s = follow.target(t_join);
        let join = [s.p.x, s.p.y];
        let next_k = |t: f64| times.partition_point(|&x| x < t).max(k + 5);
        let Some(cell) = reachable_near(lattice, &field, join) else {
            k += 5;
            continue;
        };
        // The search's cost is at least the legs' length.
        let lower = field.cost_m(cell).unwrap_or(f64::INFINITY) / speed;
        if t_dep + lower > t_join {
            k = next_k(t_dep + lower);
            continue;
        }
        tried += 1;
        if let Some(legs) = legs_to(g, lattice, &field, cell) {
            let duration = legs_duration(g, &legs);
            if t_dep + duration <= t_join {
                return Ok(Candidate {
                    t_dep,
                    dep,
                    t_join,
                    legs,
                    on_time: true,
                });
            }
            k = next_k(t_dep + duration);
        } else {
            k += 5;
        }
    }
    let legs = approach(g, lattice, &mut field, dep_cell, dep, goal)
        .or_else(|| legs_to(g, lattice, &field, goal_node))
        .ok_or(Unreachable::NoGripPath)?;
    let arrival = t_dep + legs_duration(g, &legs);
    Ok(Candidate {
        t_dep,
        dep,
        t_join: arrival.max(ctx.goal_time_s),
        on_time: arrival <= ctx.goal_time_s && ctx.tail < times.len(),
        legs,
    })
}

/// Length of the straight, vertical last leg into a goal the legs drive to \[m\]: the drone's
/// sideways error settles along it (a goal beside the drone cannot be driven to directly).
const APPROACH_M: f64 = 0.4;

/// Legs to the goal that end with a straight vertical leg of [`APPROACH_M`] into it, from
/// below (forwards) or from above (backwards), the side the drone is on first; `None` if
/// neither staging point is reachable or its last leg would not keep the clearance.
/// `to_goal` is the search from `dep_cell` to the goal: it goes on a little past the goal to
/// the staging point (which is near it), whose cost and path are then exact, instead of a
/// search of its own (A* settles in order of cost plus the heuristic, which is the same for
/// both senses of a cell, so a settled sense costs no more than the other).
fn approach(
    g: &Geometry<'_>,
    lattice: &Lattice,
    to_goal: &mut lattice::Field,
    dep_cell: usize,
    dep: [f64; 2],
    goal: [f64; 2],
) -> Option<Vec<Leg>> {
    let goal_cell = lattice.cell_of(goal)?;
    let end = lattice.centre(goal_cell);
    let sides = if dep[1] <= goal[1] {
        [-1.0, 1.0]
    } else {
        [1.0, -1.0]
    };
    for side in sides {
        let stage = lattice.cell_of([end[0], end[1] + side * APPROACH_M])?;
        let from = lattice.centre(stage);
        if !g
            .index
            .segment_keeps(from, end, g.soft.min(g.index.clearance(end)) - 1e-6)
        {
            continue;
        }
        // The staging point costs at most the goal's, a clearance-band leg of APPROACH_M and
        // a reversal more, and its heuristic at most APPROACH_M more.
        // (No lattice move costs more than SOFT_FACTOR times its length.)
        let slack = (lattice::SOFT_FACTOR + 1.0) * APPROACH_M + g.planner.cusp_cost_m;
        let own;
        let field = if to_goal.extend(lattice, stage, slack) {
            &*to_goal
        } else {
            own = lattice.search(dep_cell, stage);
            &own
        };
        let Some(mut legs) = legs_to(g, lattice, field, stage) else {
            continue;
        };
        let sense = if side < 0.0 { Sense::Up } else { Sense::Down };
        legs.push(Leg {
            from,
            to: end,
            sense,
            from_rest: true,
        });
        return Some(merge(legs));
    }
    None
}

#[cfg(test)]
mod tests;
