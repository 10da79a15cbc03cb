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
pub mod pilot;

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
}

impl Unreachable {
    /// The words in summary.json and the sweep's outputs.
    pub fn reason(self) -> &'static str {
        match self {
            Unreachable::GoalInMargin => "goal inside an obstacle's margin",
            Unreachable::Enclosed => "goal enclosed by obstacles",
            Unreachable::NoGripPath => "no grip-feasible heading at this mu",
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
    /// When the reference is at the goal and stays (trajectory clock) [s].
    pub arrival_s: f64,
    /// Straight legs in the plan.
    pub legs: usize,
    /// Reversals (forwards up <-> backwards down) in the plan.
    pub cusps: usize,
    /// Length of the legs [m].
    pub length_m: f64,
    /// The legs' corners [y, z], from the departure to the join (empty: the target alone).
    pub path: Vec<[f64; 2]>,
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
    /// The drone's position [y, z] [m].
    pub position: [f64; 2],
    /// Trajectory time [s] (the run's time less the start-up press).
    pub t: f64,
}

/// The target is on the drone when it is this near [m].
const ON_TARGET_M: f64 = 0.05;
/// The target is checked every this [s].
const SAMPLE_S: f64 = 0.05;
/// The target's speed may use this fraction of the filter's speed limit.
const SPEED_FRACTION: f64 = 0.9;
/// The lattice covers the start, the goal and the target between, and this much around [m].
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

    /// Whether the target can be followed at trajectory time `t`: (clear of the obstacles,
    /// inside the cone and the speed limit).
    fn followable(&self, reference: &Reference, t: f64) -> (bool, bool) {
        let s = reference.target(t);
        let p = [s.p.x, s.p.y];
        let clear = self.index.clearance(p) >= self.soft;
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
    let target_only = |unreachable: Option<Unreachable>, on_time: bool| Plan {
        reference: follow.clone(),
        unreachable,
        on_time,
        arrival_s: goal_time_s,
        legs: 0,
        cusps: 0,
        length_m: 0.0,
        path: Vec::new(),
    };
    if g.index.clearance(goal) < g.margin {
        return target_only(Some(Unreachable::GoalInMargin), false);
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
        return target_only(None, true);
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
        return target_only(Some(verdict.unwrap_or(Unreachable::NoGripPath)), false);
    };
    let on_time = joined && drivable;

    // The pieces: follow up to the departure, the legs, wait at the join, follow again.
    let mut pieces = Vec::new();
    if t_dep > start.t {
        pieces.push(Piece::Follow { t0: start.t });
    }
    let mut t = t_dep;
    let mut path = vec![dep];
    let mut cusps = 0;
    let mut length_m = 0.0;
    for (i, (leg, &profile)) in legs.iter().zip(&profiles(&g, &legs)).enumerate() {
        if i > 0 && leg.sense != legs[i - 1].sense {
            cusps += 1;
        }
        pieces.push(Piece::Leg {
            t0: t,
            from: leg.from,
            to: leg.to,
            profile,
        });
        t += profile.duration_s() + leg_dwell(&g, &legs, i);
        length_m += leg.length();
        path.push(leg.to);
    }
    let end = legs.last().map_or(dep, |l| l.to);
    pieces.push(Piece::Hold { t0: t, at: end });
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
    }
}

/// Lead times tried before the first unfollowable point [s] (the last: from the start).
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
    let mut h = g.planner.resolution_m;
    while ((hi[0] - lo[0]) / h) * ((hi[1] - lo[1]) / h) > MAX_CELLS as f64 {
        h *= 1.5;
    }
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
    let field = lattice.search(dep_cell, goal_cell);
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
    let legs = approach(g, lattice, dep_cell, dep, goal)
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

/// Length of the straight, vertical last leg into a goal the legs drive to [m]: the drone's
/// sideways error settles along it (a goal beside the drone cannot be driven to directly).
const APPROACH_M: f64 = 0.4;

/// Legs to the goal that end with a straight vertical leg of [`APPROACH_M`] into it, from
/// below (forwards) or from above (backwards), the side the drone is on first; `None` if
/// neither staging point is reachable or its last leg would not keep the clearance.
fn approach(
    g: &Geometry<'_>,
    lattice: &Lattice,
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
        let field = lattice.search(dep_cell, stage);
        let Some(mut legs) = legs_to(g, lattice, &field, stage) else {
            continue;
        };
        let sense = if side < 0.0 { Sense::Up } else { Sense::Down };
        legs.push(Leg {
            from,
            to: end,
            sense,
        });
        return Some(merge(legs));
    }
    None
}

/// One straight leg of a plan.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Leg {
    from: [f64; 2],
    to: [f64; 2],
    sense: Sense,
}

impl Leg {
    fn length(&self) -> f64 {
        (self.to[0] - self.from[0]).hypot(self.to[1] - self.from[1])
    }

    fn direction(&self) -> [f64; 2] {
        let l = self.length().max(1e-12);
        [
            (self.to[0] - self.from[0]) / l,
            (self.to[1] - self.from[1]) / l,
        ]
    }
}

/// The rest after leg `i`: a reversal's dwell, so that the heading can turn.
fn leg_dwell(g: &Geometry<'_>, legs: &[Leg], i: usize) -> f64 {
    match legs.get(i + 1) {
        Some(next) if next.sense != legs[i].sense => g.planner.cusp_dwell_s,
        _ => 0.0,
    }
}

/// A corner that turns this much [rad] or more is taken at rest.
const STOP_TURN_RAD: f64 = 45.0 * std::f64::consts::PI / 180.0;

/// The legs' speed profiles: at rest at the ends and at reversals, through the other corners
/// at a speed that falls linearly with the turn (at rest from [`STOP_TURN_RAD`]), and no
/// change of speed faster than the ramps allow (a forward and a backward pass).
fn profiles(g: &Geometry<'_>, legs: &[Leg]) -> Vec<LegProfile> {
    let (speed, accel) = (g.planner.speed_m_s, g.planner.accel_m_s2);
    let n = legs.len();
    // v[i]: the speed at the start of leg i; v[n] = 0 at the end.
    let mut v = vec![0.0; n + 1];
    for i in 1..n {
        let (a, b) = (&legs[i - 1], &legs[i]);
        if a.sense != b.sense {
            continue;
        }
        let (da, db) = (a.direction(), b.direction());
        let turn = (da[0] * db[1] - da[1] * db[0])
            .atan2(da[0] * db[0] + da[1] * db[1])
            .abs();
        v[i] = speed * (1.0 - turn / STOP_TURN_RAD).max(0.0);
    }
    for i in 0..n {
        v[i + 1] = v[i + 1].min(LegProfile::reachable_speed(v[i], legs[i].length(), accel));
    }
    for i in (0..n).rev() {
        v[i] = v[i].min(LegProfile::reachable_speed(
            v[i + 1],
            legs[i].length(),
            accel,
        ));
    }
    legs.iter()
        .enumerate()
        .map(|(i, l)| LegProfile::between(l.length(), v[i], speed, v[i + 1], accel))
        .collect()
}

fn legs_duration(g: &Geometry<'_>, legs: &[Leg]) -> f64 {
    profiles(g, legs)
        .iter()
        .enumerate()
        .map(|(i, p)| p.duration_s() + leg_dwell(g, legs, i))
        .sum()
}

/// The reachable cell of `p`, or of a neighbour when `p`'s own cell is blocked.
fn reachable_near(lattice: &Lattice, field: &lattice::Field, p: [f64; 2]) -> Option<usize> {
    let own = lattice.cell_of(p)?;
    if field.cost_m(own).is_some() {
        return Some(own);
    }
    let mut best: Option<(f64, usize)> = None;
    for dy in [-1.0, 0.0, 1.0] {
        for dz in [-1.0, 0.0, 1.0] {
            let q = [p[0] + dy * lattice.cell_m(), p[1] + dz * lattice.cell_m()];
            if let Some(c) = lattice.cell_of(q) {
                if let Some(cost) = field.cost_m(c) {
                    if best.is_none_or(|(b, _)| cost < b) {
                        best = Some((cost, c));
                    }
                }
            }
        }
    }
    best.map(|(_, c)| c)
}

/// The lattice path to `cell`, shortened into
/// straight legs: within each run of one sense, from each corner the farthest later point
/// that a straight leg reaches inside the cone and with no less clearance than the lattice
/// path had there (never inside the margin).
fn legs_to(
    g: &Geometry<'_>,
    lattice: &Lattice,
    field: &lattice::Field,
    cell: usize,
) -> Option<Vec<Leg>> {
    let nodes = field.path(cell)?;
    // Points and senses; the reversals split the runs.
    let mut runs: Vec<(Sense, Vec<[f64; 2]>)> = Vec::new();
    for &(c, sense) in &nodes {
        // Cell centres throughout, also at the ends: the reference steps from the drone (or
        // the target) to the first centre and back at the join by at most half a cell's
        // diagonal, and every leg stays inside the cone.
        let p = lattice.centre(c);
        match runs.last_mut() {
            Some((s, pts)) if *s == sense => pts.push(p),
            Some((_, pts)) => {
                // A reversal: the new run starts where the old one ended.
                let last = pts.last().copied().unwrap_or(p);
                runs.push((sense, vec![last, p]));
            }
            None => runs.push((sense, vec![p])),
        }
    }
    // A lone final point that only repeats the last run's end is dropped.
    runs.retain(|(_, pts)| pts.len() >= 2);
    let wanted = g.soft;
    let mut legs = Vec::new();
    for (sense, pts) in runs {
        let pts: Vec<[f64; 2]> = dedup(&pts);
        if pts.len() < 2 {
            continue;
        }
        let clear: Vec<f64> = pts.iter().map(|&p| g.index.clearance(p)).collect();
        let mut i = 0;
        while i + 1 < pts.len() {
            // The clearance a leg from i to j must keep: what the lattice path kept between.
            let end = pts.len().min(i + 2 + SHORTCUT_REACH);
            let mut floor = vec![clear[i]; end - i];
            for j in i + 1..end {
                floor[j - i] = floor[j - i - 1].min(clear[j]);
            }
            // The farthest point a straight leg reaches, looking from the far end back.
            let best = (i + 2..end)
                .rev()
                .find(|&j| {
                    let need = wanted.min(floor[j - i]) - 1e-6;
                    g.in_cone(pts[i], pts[j]) && g.index.segment_keeps(pts[i], pts[j], need)
                })
                .unwrap_or(i + 1);
            legs.push(Leg {
                from: pts[i],
                to: pts[best],
                sense,
            });
            i = best;
        }
    }
    Some(merge(legs))
}

/// Consecutive legs of one sense in one direction are one leg; legs of no length go.
fn merge(legs: Vec<Leg>) -> Vec<Leg> {
    let mut merged: Vec<Leg> = Vec::new();
    for leg in legs {
        if leg.length() < 1e-9 {
            continue;
        }
        if let Some(last) = merged.last_mut() {
            let (a, b) = (
                [last.to[0] - last.from[0], last.to[1] - last.from[1]],
                [leg.to[0] - leg.from[0], leg.to[1] - leg.from[1]],
            );
            let cross = a[0] * b[1] - a[1] * b[0];
            let dot = a[0] * b[0] + a[1] * b[1];
            if last.sense == leg.sense && cross.abs() < 1e-9 && dot > 0.0 {
                last.to = leg.to;
                continue;
            }
        }
        merged.push(leg);
    }
    merged
}

fn dedup(pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out: Vec<[f64; 2]> = Vec::with_capacity(pts.len());
    for &p in pts {
        if out
            .last()
            .is_none_or(|q| (q[0] - p[0]).hypot(q[1] - p[1]) > 1e-9)
        {
            out.push(p);
        }
    }
    out
}

#[cfg(test)]
mod tests {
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
    /// where it moves on a leg its direction is inside the grip cone, up or down.
    fn check(p: &ControllerParams, plan: &Plan, goal_time: f64) {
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
        // It ends at the goal.
        let g = plan.reference.target(goal_time).p;
        let last = plan.reference.sample(end).target.p;
        assert!((g - last).norm() < 1e-9, "ends at {last:?}, goal {g:?}");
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
    }
}
