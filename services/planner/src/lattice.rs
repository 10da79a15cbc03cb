//! The search: a grid over the wall whose moves all point inside the grip cone, up (driving
//! forwards) or down (backwards, nose up), with a reversal between the two as an edge of its
//! own cost. Dijkstra from the start gives the cost to every cell at once, so that the
//! planner can pick where to meet a moving target.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};

use crate::index::ObstacleIndex;

/// Costs are integers of 0.1 mm so that the heap orders them exactly.
const COST_UNIT_M: f64 = 1e-4;
/// Moves through the clearance band (closer than the wanted clearance, outside the margin)
/// cost this many times their length.
pub const SOFT_FACTOR: f64 = 3.0;
/// The longest primitive, in cells along each axis.
const MAX_STEP: i32 = 5;

/// Which way the drone moves along a lattice path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sense {
    /// Up the wall, driving forwards.
    Up = 0,
    /// Down the wall, driving backwards with the nose up.
    Down = 1,
}

#[derive(Debug, Clone)]
struct Primitive {
    di: i32,
    dj: i32,
    cost: u32,
    /// Cells it passes through after its start, as offsets.
    cells: Vec<(i32, i32)>,
}

impl Primitive {
    /// Its cost, [`SOFT_FACTOR`] times more through the clearance band.
    fn step_cost(&self, soft: bool) -> u32 {
        if soft {
            (f64::from(self.cost) * SOFT_FACTOR) as u32
        } else {
            self.cost
        }
    }
}

/// The grid, its clearances and the primitives of the cone.
#[derive(Debug, Clone)]
pub struct Lattice {
    origin: [f64; 2],
    h: f64,
    cols: usize,
    rows: usize,
    /// Distance from each cell's centre to the nearest obstacle edge \[m\].
    clear: Vec<f32>,
    /// Per cell: [`BLOCKED`], [`SOFT`] or 0.
    flags: Vec<u8>,
    up: Vec<Primitive>,
    /// Per (cell, sense), filled when a search first expands it and shared by every later
    /// search of the plan: bit i of the low word set when primitive i stays in the grid and
    /// crosses no blocked cell (the start's relief aside), of the high word when it crosses
    /// the clearance band; [`MASK_DONE`] once computed.
    moves: Vec<std::cell::Cell<u128>>,
    cusp_cost: u32,
    /// sin of the cone's half-angle (for the search's heuristic).
    sin_cone: f64,
}

/// Costs from the start, and the tree that gives the paths: the state of one A* search,
/// which [`Field::extend`] can take further.
#[derive(Debug, Clone)]
pub struct Field {
    dist: Vec<u32>,
    parent: Vec<u32>,
    settled: Vec<bool>,
    /// Keys (f, node) packed into one u64, f in the high word: the same order as the pair,
    /// one comparison instead of two.
    heap: BinaryHeap<Reverse<u64>>,
    /// The heuristic per cell.
    to_goal: Vec<u32>,
    start: usize,
    /// The key at which the goal was settled (`None` while the first run goes on).
    goal_key: Option<u32>,
    masks: bool,
    /// The key of the last node settled.
    last_key: u32,
    /// The last node settled by a run that stopped there, not yet expanded.
    pending: Option<usize>,
}

const NONE: u32 = u32::MAX;
/// A cell inside the margin (and not near the start at no less clearance than the start).
const BLOCKED: u8 = 1;
/// A cell inside the wanted clearance.
const SOFT: u8 = 2;
/// Around the start, margin cells no closer than the start may be crossed \[m\].
const START_RELIEF_M: f64 = 0.25;

/// Marks a computed entry of [`Lattice::moves`].
const MASK_DONE: u64 = 1 << 63;

fn gcd(a: i32, b: i32) -> i32 {
    if b == 0 {
        a.abs()
    } else {
        gcd(b, a % b)
    }
}

impl Lattice {
    /// A grid of cell `h` over the box [lo, hi], the cone of half-angle `cone` (tan), with
    /// moves blocked closer than `hard_m` to an obstacle's edge and penalised closer than
    /// `soft_m`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        index: &ObstacleIndex,
        lo: [f64; 2],
        hi: [f64; 2],
        h: f64,
        tan_cone: f64,
        hard_m: f64,
        soft_m: f64,
        cusp_cost_m: f64,
    ) -> Self {
        let cols = (((hi[0] - lo[0]) / h).ceil() as usize).max(1) + 1;
        let rows = (((hi[1] - lo[1]) / h).ceil() as usize).max(1) + 1;
        let clear: Vec<f32> = index
            .grid_clearance(lo, h, cols, rows)
            .into_iter()
            .map(|d| d as f32)
            .collect();
        let mut up = Vec::new();
        for dj in 1..=MAX_STEP {
            for di in -MAX_STEP..=MAX_STEP {
                if gcd(di, dj) != 1 || f64::from(di.abs()) > tan_cone * f64::from(dj) + 1e-9 {
                    continue;
                }
                let n = 2 * di.abs().max(dj);
                let mut cells: Vec<(i32, i32)> = Vec::new();
                for k in 1..=n {
                    let u = f64::from(k) / f64::from(n);
                    let cell = (
                        (u * f64::from(di)).round() as i32,
                        (u * f64::from(dj)).round() as i32,
                    );
                    if cells.last() != Some(&cell) && cell != (0, 0) {
                        cells.push(cell);
                    }
                }
                let len = h * f64::from(di).hypot(f64::from(dj));
                up.push(Primitive {
                    di,
                    dj,
                    cost: (len / COST_UNIT_M).round() as u32,
                    cells,
                });
            }
        }
        let flags: Vec<u8> = clear
            .iter()
            .map(|&d| {
                let d = f64::from(d);
                if d < hard_m {
                    BLOCKED
                } else if d < soft_m {
                    SOFT
                } else {
                    0
                }
            })
            .collect();
        // At most 5 x 11 primitives (|di| <= MAX_STEP, dj in 1..=MAX_STEP): bits 0..55.
        debug_assert!(up.len() < 63);
        let moves = vec![std::cell::Cell::new(0u128); cols * rows * 2];
        Lattice {
            origin: lo,
            h,
            cols,
            rows,
            clear,
            flags,
            up,
            moves,
            cusp_cost: (cusp_cost_m / COST_UNIT_M).round() as u32,
            sin_cone: (tan_cone / (1.0 + tan_cone * tan_cone).sqrt()).max(1e-6),
        }
    }

    /// Number of cells.
    pub fn cells(&self) -> usize {
        self.cols * self.rows
    }

    /// The cell nearest `p`, if inside the grid.
    pub fn cell_of(&self, p: [f64; 2]) -> Option<usize> {
        let c = ((p[0] - self.origin[0]) / self.h).round();
        let r = ((p[1] - self.origin[1]) / self.h).round();
        if c < 0.0 || r < 0.0 || c >= self.cols as f64 || r >= self.rows as f64 {
            return None;
        }
        Some(r as usize * self.cols + c as usize)
    }

    /// The cell nearest `p`, the grid's edge for a point beyond it.
    pub fn nearest_cell(&self, p: [f64; 2]) -> usize {
        let c = ((p[0] - self.origin[0]) / self.h).round();
        let r = ((p[1] - self.origin[1]) / self.h).round();
        let c = c.clamp(0.0, (self.cols.max(1) - 1) as f64) as usize;
        let r = r.clamp(0.0, (self.rows.max(1) - 1) as f64) as usize;
        r * self.cols + c
    }

    /// The centre of a cell.
    pub fn centre(&self, cell: usize) -> [f64; 2] {
        let (c, r) = (cell % self.cols, cell / self.cols);
        [
            self.origin[0] + c as f64 * self.h,
            self.origin[1] + r as f64 * self.h,
        ]
    }

    /// The cell's side \[m\].
    pub fn cell_m(&self) -> f64 {
        self.h
    }

    /// Blocked for a search from `start`: inside the margin, except near the start at no
    /// less clearance than the start's own (a drone stalled on the margin can leave it).
    /// The free and soft moves of `node` (a cell and a sense), ignoring the start's relief.
    fn move_mask(&self, node: usize) -> (u64, u64) {
        let v = self.moves[node].get();
        if v as u64 & MASK_DONE != 0 {
            return (v as u64, (v >> 64) as u64);
        }
        let (cell, sense) = (node / 2, node % 2);
        let (ci, ri) = (self.cols as i32, self.rows as i32);
        let (c, r) = ((cell % self.cols) as i32, (cell / self.cols) as i32);
        let flip = if sense == Sense::Up as usize { 1 } else { -1 };
        let (mut free, mut soft) = (MASK_DONE, 0u64);
        'moves: for (i, m) in self.up.iter().enumerate() {
            let (tc, tr) = (c + m.di, r + flip * m.dj);
            if tc < 0 || tr < 0 || tc >= ci || tr >= ri {
                continue;
            }
            let mut is_soft = false;
            for &(oc, or) in &m.cells {
                match self.flags[((r + flip * or) * ci + (c + oc)) as usize] {
                    BLOCKED => continue 'moves,
                    SOFT => is_soft = true,
                    _ => {}
                }
            }
            free |= 1 << i;
            if is_soft {
                soft |= 1 << i;
            }
        }
        self.moves[node].set(u128::from(free) | (u128::from(soft) << 64));
        (free, soft)
    }

    /// Whether a move from `cell` may touch a cell of the start's relief (then the search
    /// checks the move cell by cell instead of by the masks).
    fn near(&self, cell: usize, start: usize) -> bool {
        let (dc, dr) = (
            (cell % self.cols).abs_diff(start % self.cols),
            (cell / self.cols).abs_diff(start / self.cols),
        );
        let reach = START_RELIEF_M + self.h * f64::from(MAX_STEP) * std::f64::consts::SQRT_2;
        ((dc * dc + dr * dr) as f64).sqrt() * self.h < reach + self.h
    }

    fn blocked(&self, cell: usize, start: usize) -> bool {
        if self.flags[cell] != BLOCKED {
            return false;
        }
        let (dc, dr) = (
            (cell % self.cols).abs_diff(start % self.cols),
            (cell / self.cols).abs_diff(start / self.cols),
        );
        let near = ((dc * dc + dr * dr) as f64).sqrt() * self.h < START_RELIEF_M;
        !(near && self.clear[cell] >= self.clear[start] - 1e-3)
    }

    /// A* from `start` over (cell, sense), both senses free at the start, towards `goal`
    /// (the straight distance is the heuristic: no move costs less than its length, so it is
    /// consistent, and every cell settled before the goal has its exact cost). The search
    /// stops when the goal is settled; cells not settled by then have no cost, until
    /// [`Field::extend`] takes the same search further.
    pub fn search(&self, start: usize, goal: usize) -> Field {
        self.search_with(start, goal, true)
    }

    /// [`Lattice::search`], checking every move cell by cell when `masks` is false (the
    /// reference the masks are tested against).
    fn search_with(&self, start: usize, goal: usize, masks: bool) -> Field {
        let n = self.cells() * 2;
        let g = self.centre(goal);
        // The cone's own distance: a path that moves dy sideways inside a cone of half-angle
        // theta is at least |dy| / sin(theta) long, and at least as long as the straight line.
        // It is a norm (its unit ball is the disc cut to |dy| <= sin(theta)), no move costs
        // less than the norm of its step, so the heuristic is consistent.
        // Once per cell, not once per push.
        let to_goal: Vec<u32> = (0..self.cells())
            .map(|cell| {
                let p = self.centre(cell);
                let (dy, dz) = (p[0] - g[0], p[1] - g[1]);
                let d = (dy * dy + dz * dz).sqrt().max(dy.abs() / self.sin_cone);
                (d / COST_UNIT_M) as u32
            })
            .collect();
        let mut field = Field {
            dist: vec![NONE; n],
            parent: vec![NONE; n],
            settled: vec![false; n],
            heap: BinaryHeap::new(),
            to_goal,
            start,
            goal_key: None,
            masks,
            last_key: 0,
            pending: None,
        };
        for s in 0..2 {
            field.dist[start * 2 + s] = 0;
            field.push(field.to_goal[start], start * 2 + s);
        }
        field.run(
            self,
            |f| f.settled[goal * 2] || f.settled[goal * 2 + 1],
            None,
        );
        field.goal_key = Some(field.last_key);
        field
    }

    /// Whether `to` can be reached from `from` at all, moving between free cells in any of the
    /// eight directions (the grip cone ignored): tells "enclosed" from "no grip-feasible path".
    pub fn connected(&self, from: usize, to: usize) -> bool {
        let mut seen = vec![false; self.cells()];
        let mut queue = VecDeque::from([from]);
        seen[from] = true;
        let (cols, rows) = (self.cols as i32, self.rows as i32);
        while let Some(cell) = queue.pop_front() {
            if cell == to {
                return true;
            }
            let (c, r) = ((cell % self.cols) as i32, (cell / self.cols) as i32);
            for (dc, dr) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (nc, nr) = (c + dc, r + dr);
                if nc < 0 || nr < 0 || nc >= cols || nr >= rows {
                    continue;
                }
                let k = (nr * cols + nc) as usize;
                if !seen[k] && !self.blocked(k, from) {
                    seen[k] = true;
                    queue.push_back(k);
                }
            }
        }
        false
    }
}

impl Field {
    /// Settled cost of `node`, if settled.
    fn settled_dist(&self, node: usize) -> u32 {
        if self.settled[node] {
            self.dist[node]
        } else {
            NONE
        }
    }

    /// The cost [m-equivalent] to reach `cell` in its better sense, if settled.
    pub fn cost_m(&self, cell: usize) -> Option<f64> {
        let d = self
            .settled_dist(cell * 2)
            .min(self.settled_dist(cell * 2 + 1));
        (d != NONE).then(|| f64::from(d) * COST_UNIT_M)
    }

    /// Goes on with the search after the goal until `cell` has a settled sense, or the keys
    /// pass the goal's by `slack_m`: a cell near the goal that a later question needs (the
    /// approach's staging point) gets its exact cost from the same search. Whether it has.
    pub fn extend(&mut self, lattice: &Lattice, cell: usize, slack_m: f64) -> bool {
        let limit = self
            .goal_key
            .map(|k| k.saturating_add((slack_m.max(0.0) / COST_UNIT_M) as u32));
        self.run(
            lattice,
            |f| f.settled[cell * 2] || f.settled[cell * 2 + 1],
            limit,
        );
        self.cost_m(cell).is_some()
    }

    fn push(&mut self, f: u32, node: usize) {
        self.heap.push(Reverse((u64::from(f) << 32) | node as u64));
    }

    /// Pops and expands until `done` (checked after each node is settled, before it is
    /// expanded; that node is expanded by a later run) or a key beyond `limit`, which stays
    /// on the heap.
    fn run(&mut self, lat: &Lattice, done: impl Fn(&Field) -> bool, limit: Option<u32>) {
        if done(self) {
            return;
        }
        // A node settled by an earlier run's last step was not expanded then.
        if let Some(k) = self.pending.take() {
            self.expand(lat, k);
        }
        while let Some(&Reverse(k)) = self.heap.peek() {
            if limit.is_some_and(|l| (k >> 32) as u32 > l) {
                return;
            }
            self.heap.pop();
            let node = (k & 0xffff_ffff) as usize;
            if self.settled[node] {
                continue;
            }
            self.settled[node] = true;
            self.last_key = (k >> 32) as u32;
            if done(self) {
                self.pending = Some(node);
                return;
            }
            self.expand(lat, node);
        }
    }

    /// Relaxes the moves out of the settled `node`.
    fn expand(&mut self, lat: &Lattice, node: usize) {
        let d = self.dist[node];
        let (cell, sense) = (node / 2, node % 2);
        // A reversal: same cell, the other sense.
        let other = cell * 2 + (1 - sense);
        let nd = d.saturating_add(lat.cusp_cost);
        if nd < self.dist[other] {
            self.dist[other] = nd;
            self.parent[other] = node as u32;
            self.push(nd.saturating_add(self.to_goal[cell]), other);
        }
        let (c, r) = ((cell % lat.cols) as i32, (cell / lat.cols) as i32);
        let (cols, rows) = (lat.cols as i32, lat.rows as i32);
        let flip = if sense == Sense::Up as usize { 1 } else { -1 };
        if self.masks && !lat.near(cell, self.start) {
            // Away from the start the precomputed masks say which moves are free.
            let (free, soft) = lat.move_mask(node);
            for (i, m) in lat.up.iter().enumerate() {
                if free & (1 << i) != 0 {
                    let to_cell = ((r + flip * m.dj) * cols + c + m.di) as usize;
                    self.relax(
                        node,
                        d,
                        to_cell * 2 + sense,
                        m.step_cost(soft & (1 << i) != 0),
                    );
                }
            }
            return;
        }
        'moves: for m in &lat.up {
            let (tc, tr) = (c + m.di, r + flip * m.dj);
            if tc < 0 || tr < 0 || tc >= cols || tr >= rows {
                continue;
            }
            let mut soft = false;
            for &(oc, or) in &m.cells {
                let k = ((r + flip * or) * cols + (c + oc)) as usize;
                match lat.flags[k] {
                    BLOCKED if lat.blocked(k, self.start) => continue 'moves,
                    SOFT => soft = true,
                    _ => {}
                }
            }
            let to_cell = (tr * cols + tc) as usize;
            self.relax(node, d, to_cell * 2 + sense, m.step_cost(soft));
        }
    }

    /// A move from `node` (at cost `d`) to `to` at `step`: kept if it is shorter.
    fn relax(&mut self, node: usize, d: u32, to: usize, step: u32) {
        let nd = d.saturating_add(step);
        if nd < self.dist[to] {
            self.dist[to] = nd;
            self.parent[to] = node as u32;
            self.push(nd.saturating_add(self.to_goal[to / 2]), to);
        }
    }

    /// The path from the start to `cell` in its better settled sense: (cell, sense) per node.
    pub fn path(&self, cell: usize) -> Option<Vec<(usize, Sense)>> {
        let (a, b) = (cell * 2, cell * 2 + 1);
        let mut node = if self.settled_dist(a) <= self.settled_dist(b) {
            a
        } else {
            b
        };
        if self.settled_dist(node) == NONE {
            return None;
        }
        let mut out = Vec::new();
        loop {
            let sense = if node % 2 == 0 {
                Sense::Up
            } else {
                Sense::Down
            };
            out.push((node / 2, sense));
            let p = self.parent[node];
            if p == NONE {
                break;
            }
            node = p as usize;
        }
        out.reverse();
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gecko_control::Obstacle;

    /// The move masks change nothing: over a cluttered wall, searches from several starts
    /// (some inside the margin, where the start's relief applies) give the same costs and
    /// the same tree as checking every move cell by cell.
    #[test]
    fn the_move_masks_give_the_searches_of_the_cell_by_cell_checks() {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let obstacles: Vec<Obstacle> = (0..60)
            .map(|_| Obstacle {
                centre: [rnd() * 6.0 - 3.0, rnd() * 8.0],
                radius_m: 0.1 + rnd() * 0.4,
            })
            .collect();
        let index = ObstacleIndex::new(&obstacles, 0.5);
        let tan_cone = 0.45;
        let lattice = Lattice::new(
            &index,
            [-3.0, -1.0],
            [3.0, 9.0],
            0.05,
            tan_cone,
            0.02,
            0.1,
            0.5,
        );
        let mut compared = 0;
        for (k, o) in obstacles.iter().take(12).enumerate() {
            // Every other start 1 cm from an obstacle's edge: inside the margin, relieved.
            let a = if k % 2 == 0 {
                lattice.cell_of([o.centre[0] + o.radius_m + 0.01, o.centre[1]])
            } else {
                lattice.cell_of([rnd() * 5.0 - 2.5, rnd() * 3.0])
            };
            let b = lattice.cell_of([rnd() * 5.0 - 2.5, 5.0 + rnd() * 3.0]);
            let (Some(a), Some(b)) = (a, b) else { continue };
            let fast = lattice.search(a, b);
            let slow = lattice.search_with(a, b, false);
            assert_eq!(fast.dist, slow.dist);
            assert_eq!(fast.parent, slow.parent);
            assert_eq!(fast.settled, slow.settled);
            compared += 1;
        }
        assert!(compared >= 8);
    }

    /// A search taken on past its goal to a cell near it gives that cell the cost a search of
    /// its own to it finds, and the goal keeps its cost.
    #[test]
    fn a_search_extended_past_its_goal_gives_a_nearby_cell_its_own_search_cost() {
        let obstacles = vec![
            Obstacle {
                centre: [0.3, 2.0],
                radius_m: 0.4,
            },
            Obstacle {
                centre: [-0.8, 3.5],
                radius_m: 0.3,
            },
        ];
        let index = ObstacleIndex::new(&obstacles, 0.5);
        let lattice = Lattice::new(&index, [-3.0, -1.0], [3.0, 7.0], 0.05, 0.5, 0.02, 0.1, 0.5);
        let cell = |p: [f64; 2]| lattice.cell_of(p).unwrap_or_else(|| panic!("{p:?}"));
        let (start, goal) = (cell([0.0, 0.0]), cell([0.4, 4.0]));
        let mut extended = 0;
        for near in [[0.4, 3.6], [0.4, 4.4], [0.1, 4.0], [0.9, 4.3]] {
            let near = cell(near);
            let mut field = lattice.search(start, goal);
            let goal_cost = field.cost_m(goal);
            assert!(goal_cost.is_some());
            if field.extend(&lattice, near, 2.1) {
                extended += 1;
                let own = lattice.search(start, near);
                assert_eq!(field.cost_m(near), own.cost_m(near), "cell {near}");
            }
            assert_eq!(field.cost_m(goal), goal_cost);
        }
        assert!(extended >= 3, "{extended}");
        // A slack of nothing takes it no further than the goal's own key.
        let mut field = lattice.search(start, goal);
        assert!(!field.extend(&lattice, cell([0.4, 4.4]), 0.0));
    }
}
