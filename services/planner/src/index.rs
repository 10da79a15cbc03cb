//! A uniform bucket grid over the obstacles, so that the clearance of a point or a segment
//! looks only at the obstacles near it: the cost of a query does not grow with the wall.

use gecko_control::Obstacle;

/// Obstacles bucketed by the cells of a square grid their grown disc touches.
#[derive(Debug, Clone)]
pub struct ObstacleIndex {
    obstacles: Vec<Obstacle>,
    origin: [f64; 2],
    cell: f64,
    cols: usize,
    rows: usize,
    /// Start of each cell's run in `members` (cols * rows + 1 entries).
    starts: Vec<u32>,
    members: Vec<u32>,
    /// How far beyond its radius an obstacle is bucketed \[m\]: queries reach this far.
    reach: f64,
}

impl ObstacleIndex {
    /// Buckets `obstacles` so that clearance queries up to `reach` beyond an edge are exact.
    pub fn new(obstacles: &[Obstacle], reach: f64) -> Self {
        let cell = 1.0;
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for o in obstacles {
            for k in 0..2 {
                lo[k] = lo[k].min(o.centre[k] - o.radius_m - reach);
                hi[k] = hi[k].max(o.centre[k] + o.radius_m + reach);
            }
        }
        if obstacles.is_empty() {
            lo = [0.0; 2];
            hi = [0.0; 2];
        }
        let cols = (((hi[0] - lo[0]) / cell).ceil() as usize).clamp(1, 4096);
        let rows = (((hi[1] - lo[1]) / cell).ceil() as usize).clamp(1, 4096);
        let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); cols * rows];
        let clampi = |v: f64, n: usize| (v.floor().max(0.0) as usize).min(n - 1);
        for (i, o) in obstacles.iter().enumerate() {
            let r = o.radius_m + reach;
            let (c0, c1) = (
                clampi((o.centre[0] - r - lo[0]) / cell, cols),
                clampi((o.centre[0] + r - lo[0]) / cell, cols),
            );
            let (r0, r1) = (
                clampi((o.centre[1] - r - lo[1]) / cell, rows),
                clampi((o.centre[1] + r - lo[1]) / cell, rows),
            );
            for row in r0..=r1 {
                for col in c0..=c1 {
                    buckets[row * cols + col].push(i as u32);
                }
            }
        }
        let mut starts = Vec::with_capacity(cols * rows + 1);
        let mut members = Vec::new();
        for b in &buckets {
            starts.push(members.len() as u32);
            members.extend_from_slice(b);
        }
        starts.push(members.len() as u32);
        ObstacleIndex {
            obstacles: obstacles.to_vec(),
            origin: lo,
            cell,
            cols,
            rows,
            starts,
            members,
            reach,
        }
    }

    /// The obstacles.
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles
    }

    /// Calls `f` with every obstacle whose bucketed disc may touch the box [lo, hi]
    /// (an obstacle can come more than once).
    fn near(&self, lo: [f64; 2], hi: [f64; 2], mut f: impl FnMut(&Obstacle)) {
        self.near_while(lo, hi, |o| {
            f(o);
            true
        });
    }

    /// [`ObstacleIndex::near`], stopping as soon as `f` returns false.
    fn near_while(&self, lo: [f64; 2], hi: [f64; 2], mut f: impl FnMut(&Obstacle) -> bool) {
        if self.obstacles.is_empty() {
            return;
        }
        let col = |v: f64| ((v - self.origin[0]) / self.cell).floor();
        let row = |v: f64| ((v - self.origin[1]) / self.cell).floor();
        let (c0, c1, r0, r1) = (col(lo[0]), col(hi[0]), row(lo[1]), row(hi[1]));
        if c1 < 0.0 || r1 < 0.0 || c0 >= self.cols as f64 || r0 >= self.rows as f64 {
            return;
        }
        let (c0, r0) = (c0.max(0.0) as usize, r0.max(0.0) as usize);
        let (c1, r1) = (
            (c1 as usize).min(self.cols - 1),
            (r1 as usize).min(self.rows - 1),
        );
        for r in r0..=r1 {
            for c in c0..=c1 {
                let b = r * self.cols + c;
                let (s, e) = (self.starts[b] as usize, self.starts[b + 1] as usize);
                for &i in &self.members[s..e] {
                    if !f(&self.obstacles[i as usize]) {
                        return;
                    }
                }
            }
        }
    }

    /// Distance from `p` to the nearest obstacle's edge \[m\] (< 0 inside), exact up to the
    /// index's reach; `reach` when no obstacle is that near.
    pub fn clearance(&self, p: [f64; 2]) -> f64 {
        self.segment_clearance(p, p)
    }

    /// Whether the segment a-b keeps at least `need` from every obstacle's edge (`need` at
    /// most the reach); stops at the first obstacle that is nearer.
    pub fn segment_keeps(&self, a: [f64; 2], b: [f64; 2], need: f64) -> bool {
        let lo = [a[0].min(b[0]), a[1].min(b[1])];
        let hi = [a[0].max(b[0]), a[1].max(b[1])];
        let mut ok = true;
        self.near_while(lo, hi, |o| {
            ok = point_segment_distance(o.centre, a, b) - o.radius_m >= need;
            ok
        });
        ok
    }

    /// The clearance of every point of the grid `origin + (c h, r h)`, c < cols, r < rows,
    /// row by row: the same values as [`ObstacleIndex::clearance`] at each point, found by
    /// visiting each obstacle's cells within its reach instead of each cell's obstacles.
    pub fn grid_clearance(&self, origin: [f64; 2], h: f64, cols: usize, rows: usize) -> Vec<f64> {
        let mut clear = vec![self.reach; cols * rows];
        if cols == 0 || rows == 0 || h <= 0.0 {
            return clear;
        }
        let span = |lo: f64, hi: f64, o: f64, n: usize| -> Option<(usize, usize)> {
            let (a, b) = (((lo - o) / h).ceil(), ((hi - o) / h).floor());
            if b < 0.0 || a > (n - 1) as f64 || a > b {
                return None;
            }
            Some((a.max(0.0) as usize, (b as usize).min(n - 1)))
        };
        for o in &self.obstacles {
            // Points farther than radius + reach from the centre keep `reach`.
            let r = o.radius_m + self.reach;
            let (Some((c0, c1)), Some((r0, r1))) = (
                span(o.centre[0] - r, o.centre[0] + r, origin[0], cols),
                span(o.centre[1] - r, o.centre[1] + r, origin[1], rows),
            ) else {
                continue;
            };
            for row in r0..=r1 {
                let z = origin[1] + row as f64 * h;
                for col in c0..=c1 {
                    let p = [origin[0] + col as f64 * h, z];
                    let d = point_segment_distance(o.centre, p, p) - o.radius_m;
                    let k = row * cols + col;
                    clear[k] = clear[k].min(d);
                }
            }
        }
        clear
    }

    /// Least distance from the segment a-b to an obstacle's edge \[m\], exact up to the reach.
    pub fn segment_clearance(&self, a: [f64; 2], b: [f64; 2]) -> f64 {
        let lo = [a[0].min(b[0]), a[1].min(b[1])];
        let hi = [a[0].max(b[0]), a[1].max(b[1])];
        let mut best = self.reach;
        self.near(lo, hi, |o| {
            best = best.min(point_segment_distance(o.centre, a, b) - o.radius_m);
        });
        best
    }
}

/// Distance from `p` to the segment a-b.
pub fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let u = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (ex, ey) = (p[0] - a[0] - u * dx, p[1] - a[1] - u * dy);
    // sqrt of the sum, not hypot: hypot guards against overflow at a large cost, and wall
    // coordinates are metres.
    (ex * ex + ey * ey).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_index_agrees_with_a_scan_of_every_obstacle() {
        let mut obstacles = Vec::new();
        let mut x = 12345u64;
        let mut rnd = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..300 {
            obstacles.push(Obstacle {
                centre: [rnd() * 20.0 - 10.0, rnd() * 30.0],
                radius_m: 0.1 + rnd() * 0.5,
            });
        }
        let reach = 2.0;
        let index = ObstacleIndex::new(&obstacles, reach);
        for _ in 0..2000 {
            let a = [rnd() * 24.0 - 12.0, rnd() * 34.0 - 2.0];
            let b = [a[0] + rnd() * 2.0 - 1.0, a[1] + rnd() * 2.0 - 1.0];
            let scan = obstacles
                .iter()
                .map(|o| point_segment_distance(o.centre, a, b) - o.radius_m)
                .fold(reach, f64::min);
            assert!((index.segment_clearance(a, b) - scan).abs() < 1e-12);
            for need in [0.0, 0.1, 0.5] {
                assert_eq!(index.segment_keeps(a, b, need), scan >= need);
            }
        }
        // The grid's clearances are the point queries', to the bit, over a grid that reaches
        // past the obstacles on every side.
        let (origin, h, cols, rows) = ([-13.0, -3.5], 0.07, 380, 540);
        let grid = index.grid_clearance(origin, h, cols, rows);
        for (k, &g) in grid.iter().enumerate() {
            let p = [
                origin[0] + (k % cols) as f64 * h,
                origin[1] + (k / cols) as f64 * h,
            ];
            assert_eq!(g, index.clearance(p), "point {p:?}");
        }
    }
}
