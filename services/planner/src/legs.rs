//! The plan as straight legs: their speed profiles, dwells at cusps, durations, and the
//! legs from a lattice path.

use super::*;

/// One straight leg of a plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Leg {
    pub(super) from: [f64; 2],
    pub(super) to: [f64; 2],
    pub(super) sense: Sense,
    /// Driven from rest after a dwell (the approach into a goal: the drone turns to the leg
    /// in place, so that it enters it without the sideways overshoot of a corner).
    pub(super) from_rest: bool,
}

impl Leg {
    pub(super) fn length(&self) -> f64 {
        (self.to[0] - self.from[0]).hypot(self.to[1] - self.from[1])
    }

    pub(super) fn direction(&self) -> [f64; 2] {
        let l = self.length().max(1e-12);
        [
            (self.to[0] - self.from[0]) / l,
            (self.to[1] - self.from[1]) / l,
        ]
    }
}

/// The rest after leg `i`: a reversal's dwell (or one before a leg driven from rest), so
/// that the heading can turn.
pub(super) fn leg_dwell(g: &Geometry<'_>, legs: &[Leg], i: usize) -> f64 {
    match legs.get(i + 1) {
        Some(next) if next.sense != legs[i].sense || next.from_rest => g.planner.cusp_dwell_s,
        _ => 0.0,
    }
}

/// A corner that turns this much \[rad\] or more is taken at rest.
pub(super) const STOP_TURN_RAD: f64 = 45.0 * std::f64::consts::PI / 180.0;

/// The legs' speed profiles: at rest at the ends and at reversals, through the other corners
/// at a speed that falls linearly with the turn (at rest from [`STOP_TURN_RAD`]), and no
/// change of speed faster than the ramps allow (a forward and a backward pass).
pub(super) fn profiles(g: &Geometry<'_>, legs: &[Leg]) -> Vec<LegProfile> {
    let (speed, accel) = (g.planner.speed_m_s, g.planner.accel_m_s2);
    let n = legs.len();
    // v[i]: the speed at the start of leg i; v[n] = 0 at the end.
    let mut v = vec![0.0; n + 1];
    for i in 1..n {
        let (a, b) = (&legs[i - 1], &legs[i]);
        if a.sense != b.sense || b.from_rest {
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

pub(super) fn legs_duration(g: &Geometry<'_>, legs: &[Leg]) -> f64 {
    profiles(g, legs)
        .iter()
        .enumerate()
        .map(|(i, p)| p.duration_s() + leg_dwell(g, legs, i))
        .sum()
}

/// The reachable cell of `p`, or of a neighbour when `p`'s own cell is blocked.
pub(super) fn reachable_near(
    lattice: &Lattice,
    field: &lattice::Field,
    p: [f64; 2],
) -> Option<usize> {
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
pub(super) fn legs_to(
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
                from_rest: false,
            });
            i = best;
        }
    }
    Some(widen_reversals(g, merge(legs)))
}

/// Moves each reversal to where both of its legs run along the edge of the cone, when that
/// is shorter and both new legs keep the clearance the old ones had (never less than the
/// margin). The lattice's moves only approximate the cone's edge (their steepest sideways
/// slope is a ratio of small integers), so a switchback found on it climbs higher than it
/// needs; from the corner before the reversal A to the one after it C, the legs at the
/// edge meet at the point B' with |B'y - Ay| = t |B'z - Az| and |Cy - B'y| = t |Cz - B'z|.
pub(super) fn widen_reversals(g: &Geometry<'_>, mut legs: Vec<Leg>) -> Vec<Leg> {
    // Slightly inside the cone, so that rounding never puts a leg outside it.
    let t = g.tan_cone * (1.0 - 1e-6);
    for i in 1..legs.len() {
        let (first, second) = (legs[i - 1], legs[i]);
        if first.sense == second.sense {
            continue;
        }
        let (a, b, c) = (first.from, first.to, second.to);
        let side = c[0] - a[0];
        // Both legs must move sideways the same way (or not at all) for the edge to help.
        if (b[0] - a[0]) * side < 0.0 || (c[0] - b[0]) * side < 0.0 {
            continue;
        }
        // Up then down (the reversal on top, s = 1) or down then up (at the bottom, s = -1):
        // the two drops from the reversal to a and to c add to |side| / t, their difference is
        // the rise from c to a.
        let s = if first.sense == Sense::Up { 1.0 } else { -1.0 };
        let total = side.abs() / t.max(1e-9);
        let d_a = (total + s * (c[1] - a[1])) / 2.0;
        let d_c = (total - s * (c[1] - a[1])) / 2.0;
        if d_a <= 0.0 || d_c <= 0.0 {
            continue;
        }
        let w = [a[0] + side.signum() * t * d_a, a[1] + s * d_a];
        let old = first.length() + second.length();
        let new = (w[0] - a[0]).hypot(w[1] - a[1]) + (c[0] - w[0]).hypot(c[1] - w[1]);
        if new >= old - 1e-6 {
            continue;
        }
        let need = g
            .soft
            .min(g.index.segment_clearance(a, b))
            .min(g.index.segment_clearance(b, c))
            .max(g.margin)
            - 1e-6;
        if g.in_area(w)
            && g.in_cone(a, w)
            && g.in_cone(w, c)
            && g.index.segment_keeps(a, w, need)
            && g.index.segment_keeps(w, c, need)
        {
            legs[i - 1].to = w;
            legs[i].from = w;
        }
    }
    legs
}

/// Consecutive legs of one sense in one direction are one leg; legs of no length go.
pub(super) fn merge(legs: Vec<Leg>) -> Vec<Leg> {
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
            if last.sense == leg.sense && !leg.from_rest && cross.abs() < 1e-9 && dot > 0.0 {
                last.to = leg.to;
                continue;
            }
        }
        merged.push(leg);
    }
    merged
}

pub(super) fn dedup(pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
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
