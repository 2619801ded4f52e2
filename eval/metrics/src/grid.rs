//! Exact nearest-neighbour distances for the Chamfer distance: [`crate::chamfer`]'s search,
//! and [`crate::visible_chamfer`]'s where its image window would be large.
//!
//! Why not the k-d tree of `rhpipe_geometry`: the Chamfer's point sets are a rendered
//! view's visible surface points (~10⁵ at 512²), dense and surface-like, and each is queried
//! once per view and method. The tree's build (a sort per level) and its branchy descent
//! took a quarter of `evaluate`. A uniform grid over the points' bounding box, filled by a
//! counting sort (two linear passes), answers a query from the 27 cells around it for almost
//! every point, since the other set's nearest point is usually closer than one cell, and
//! skips those of them farther than the best point found so far.
//!
//! In `visible_chamfer` the grid answers the points whose nearest neighbour is far (the
//! other render's surface moved away there): several shells of mostly empty cells. So a
//! shell skips an empty row of cells, or one farther than the best so far, in one test, and
//! an empty cell before any distance arithmetic (the visible Chamfer ~40% faster for it).
//!
//! The search is exact: cells are visited in shells of growing Chebyshev radius r around
//! the query's cell, and it stops once the best distance is at most the distance from the
//! query to the nearest face of the visited cube that has cells beyond it (at least r·h,
//! h: the cell side), the least distance of any point not yet seen. Distances are
//! computed in f64 from the f32 coordinates, like scipy's cKDTree on float32 input.

use rhpipe_geometry::Vec3;

/// The cells per axis for `n` points is about `CELLS_PER_SQRT_N * sqrt(n)`: a surface
/// sampled by n points crosses about (that)² · (a small factor) cells, a few points each.
const CELLS_PER_SQRT_N: f64 = 0.25;
/// At most this many cells per axis (the offsets table is 4 bytes per cell).
const MAX_CELLS_PER_AXIS: usize = 256;

/// The points sorted by cell, and each cell's range in that order.
pub struct PointGrid {
    origin: [f64; 3],
    cell: f64,
    dims: [usize; 3],
    /// `start[c]..start[c + 1]` are cell c's points in `points`.
    start: Vec<u32>,
    points: Vec<[f64; 3]>,
}

impl PointGrid {
    pub fn new(points: &[Vec3]) -> PointGrid {
        // The bounding box in f32: that of the f64 coordinates (the widening is exact).
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if points.is_empty() {
            return PointGrid { origin: [0.0; 3], cell: 1.0, dims: [1; 3], start: vec![0, 0], points: Vec::new() };
        }
        let (lo, hi) = (lo.map(f64::from), hi.map(f64::from));
        let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f64, f64::max);
        let per_axis = ((points.len() as f64).sqrt() * CELLS_PER_SQRT_N).clamp(1.0, MAX_CELLS_PER_AXIS as f64);
        // A degenerate cloud (every point equal) still gets a positive cell.
        let cell = if extent > 0.0 { extent / per_axis } else { 1.0 };
        let dims: [usize; 3] = std::array::from_fn(|k| ((hi[k] - lo[k]) / cell).floor() as usize + 1);
        let mut grid = PointGrid { origin: lo, cell, dims, start: Vec::new(), points: Vec::new() };
        // Each point's cell, as `cell_of` finds it: every point is at or above the origin,
        // where its floor is a truncation. (At most MAX_CELLS_PER_AXIS³ cells: u32.)
        let cells: Vec<u32> = points
            .iter()
            .map(|p| {
                grid.cell_index(std::array::from_fn(|k| {
                    (((f64::from(p[k]) - lo[k]) / cell) as i64).min(dims[k] as i64 - 1)
                })) as u32
            })
            .collect();
        // A counting sort: the cells' sizes, their starts, then each point at its cell's
        // cursor (which ends at the next cell's start, so the starts are shifted back after).
        let total = dims[0] * dims[1] * dims[2];
        let mut start = vec![0u32; total + 1];
        for &c in &cells {
            start[c as usize + 1] += 1;
        }
        for c in 0..total {
            start[c + 1] += start[c];
        }
        let mut sorted = vec![[0.0f64; 3]; points.len()];
        for (p, &c) in points.iter().zip(&cells) {
            sorted[start[c as usize] as usize] = p.map(f64::from);
            start[c as usize] += 1;
        }
        start.copy_within(0..total - 1, 1);
        start[0] = 0;
        grid.start = start;
        grid.points = sorted;
        grid
    }

    /// The cell of a position (outside the grid for some queries).
    fn cell_of(&self, p: [f64; 3]) -> [i64; 3] {
        std::array::from_fn(|k| (floor((p[k] - self.origin[k]) / self.cell) as i64).clamp(i64::MIN / 4, i64::MAX / 4))
    }

    /// The index of a cell inside the grid.
    fn cell_index(&self, c: [i64; 3]) -> usize {
        (c[2] as usize * self.dims[1] + c[1] as usize) * self.dims[0] + c[0] as usize
    }

    /// With a bound: a point at most sqrt(bound) away exists, so the nearest is in the cells
    /// that meet the box q ± sqrt(bound) — usually one to eight cells, where the shells
    /// would visit 27. Every point strictly nearer lies inside the box on each axis, and
    /// `cell_of` is monotone, so its cell is among them (the radius is widened by a hair for
    /// the square root's rounding).
    fn nearest_in_box(&self, q: [f64; 3], bound: f64) -> f64 {
        let radius = bound.sqrt() * (1.0 + 1e-9);
        let (lo, hi) = (
            self.cell_of([q[0] - radius, q[1] - radius, q[2] - radius]),
            self.cell_of([q[0] + radius, q[1] + radius, q[2] + radius]),
        );
        let range = |k: usize| lo[k].max(0)..=hi[k].min(self.dims[k] as i64 - 1);
        let mut best = bound;
        for z in range(2) {
            for y in range(1) {
                // One row of cells is one run of points (cells are sorted x-fastest).
                let (x0, x1) = (*range(0).start(), *range(0).end());
                if x0 > x1 {
                    continue;
                }
                let (first, last) = (self.cell_index([x0, y, z]), self.cell_index([x1, y, z]));
                for p in &self.points[self.start[first] as usize..self.start[last + 1] as usize] {
                    best = nearer(best, squared(*p, q));
                }
            }
        }
        best
    }

    /// The squared distance from `q` to the nearest point; `None` for an empty grid.
    pub fn nearest_squared(&self, q: Vec3) -> Option<f64> {
        self.nearest_squared_within(q, f64::INFINITY)
    }

    /// The same, given `bound`: the squared distance from `q` to one of the points (as
    /// `squared_distance` computes it), or infinity. The search then skips every cell
    /// farther than it from the start and usually ends in the query's own cell; the answer
    /// is the same.
    pub fn nearest_squared_within(&self, q: Vec3, bound: f64) -> Option<f64> {
        if self.points.is_empty() {
            return None;
        }
        let q = q.map(f64::from);
        // A box within about a cell's side meets at most eight cells: searched directly.
        // Around a larger one the shells find the nearest point sooner.
        if bound <= self.cell * self.cell {
            return Some(self.nearest_in_box(q, bound));
        }
        let centre = self.cell_of(q);
        let dims = self.dims.map(|d| d as i64);
        // The first shell that meets the grid, and the last that can hold a point.
        let outside = (0..3).map(|k| (-centre[k]).max(centre[k] - (dims[k] - 1)).max(0)).max().unwrap_or(0);
        let last =
            (0..3).map(|k| centre[k].max(dims[k] - 1 - centre[k]).max(centre[k] - (dims[k] - 1))).max().unwrap_or(0);
        let mut best = bound;
        for r in outside..=last {
            let range = |k: usize| ((centre[k] - r).max(0), (centre[k] + r).min(dims[k] - 1));
            let ((x0, x1), (y0, y1), (z0, z1)) = (range(0), range(1), range(2));
            // The squared distance from q to a cell's slab along axis k: a cell farther than
            // the best distance so far cannot hold the nearest point.
            let gap2 = |k: usize, c: i64| {
                let lo = self.origin[k] + c as f64 * self.cell;
                (lo - q[k]).max(q[k] - (lo + self.cell)).max(0.0).powi(2)
            };
            let scan = |best: &mut f64, x: i64, y: i64, z: i64, [gy2, gz2]: [f64; 2]| {
                // Most cells are empty (the points lie on a surface): that is checked first.
                let c = self.cell_index([x, y, z]);
                let (first, end) = (self.start[c] as usize, self.start[c + 1] as usize);
                if first == end || gap2(0, x) + gy2 + gz2 >= *best {
                    return;
                }
                for p in &self.points[first..end] {
                    *best = nearer(*best, squared(*p, q));
                }
            };
            for z in z0..=z1 {
                for y in y0..=y1 {
                    // A row of cells shares its y and z slabs: a row farther than the best, or
                    // empty (one run of points, cells being sorted x-fastest), is skipped whole.
                    // (Floating-point addition is monotone: gy² + gz² >= best implies the
                    // cells' gx² + gy² + gz² >= best, so this skips only what they would.)
                    let row = [gap2(1, y), gap2(2, z)];
                    if row[0] + row[1] >= best {
                        continue;
                    }
                    if (z - centre[2]).abs() < r && (y - centre[1]).abs() < r {
                        // Inside the shell's yz-extent only its two x ends belong to it.
                        for x in [centre[0] - r, centre[0] + r] {
                            if (x0..=x1).contains(&x) {
                                scan(&mut best, x, y, z, row);
                            }
                        }
                    } else if self.start[self.cell_index([x0, y, z])] < self.start[self.cell_index([x1, y, z]) + 1] {
                        for x in x0..=x1 {
                            scan(&mut best, x, y, z, row);
                        }
                    }
                }
            }
            // Any point not yet seen lies outside the cube of cells visited (and inside the
            // grid): at least the distance from q to that cube's nearest face with cells
            // beyond it (less a hair for the cells' floating-point edges).
            let mut reach = f64::INFINITY;
            for k in 0..3 {
                if centre[k] - r > 0 {
                    reach = reach.min(q[k] - (self.origin[k] + (centre[k] - r) as f64 * self.cell));
                }
                if centre[k] + r < dims[k] - 1 {
                    reach = reach.min(self.origin[k] + (centre[k] + r + 1) as f64 * self.cell - q[k]);
                }
            }
            let reach = reach.max(0.0) * (1.0 - 1e-9);
            if best <= reach * reach {
                break;
            }
        }
        Some(best)
    }
}

/// The squared distance of two points, in f64 from their f32 coordinates: the grid's
/// measure, for the bounds given to `nearest_squared_within`.
pub fn squared_distance(a: Vec3, b: Vec3) -> f64 {
    squared(a.map(f64::from), b.map(f64::from))
}

/// The lesser of a best distance so far and a new one: `f64::min` for the distances here
/// (never NaN), as a compare and select — `min`'s NaN handling cost a tenth of the search.
#[inline(always)]
pub(crate) fn nearer(best: f64, d: f64) -> f64 {
    if d < best {
        d
    } else {
        best
    }
}

/// `x.floor()`, exactly, without the library call `f64::floor` is on the baseline x86-64
/// target (no SSE4.1 `roundsd`): truncate, then step down where truncation rounded up.
#[inline(always)]
pub(crate) fn floor(x: f64) -> f64 {
    // From 2^52 on every f64 is an integer (and NaN or infinity is its own floor): the
    // negated comparison is what sends NaN here too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !(x.abs() < 4503599627370496.0) {
        return x;
    }
    let t = x as i64 as f64;
    // (copysign: -0.0's floor is -0.0)
    if t > x {
        t - 1.0
    } else {
        t.copysign(x)
    }
}

fn squared(p: [f64; 3], q: [f64; 3]) -> f64 {
    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(points: &[Vec3], q: Vec3) -> f64 {
        points
            .iter()
            .map(|p| (0..3).map(|k| (f64::from(p[k]) - f64::from(q[k])).powi(2)).sum::<f64>())
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn floor_is_the_library_floor() {
        let mut values = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999999999,
            -2.000000001,
            1e15 + 0.5,
            -1e15 - 0.5,
            4503599627370495.5,
            -4503599627370495.5,
            4503599627370496.0,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
        ];
        values.extend((-2000..2000).map(|i| i as f64 * 0.37 + 0.001));
        for x in values {
            assert_eq!(floor(x).to_bits(), x.floor().to_bits(), "floor({x})");
        }
        assert!(floor(f64::NAN).is_nan());
    }

    #[test]
    fn nearest_is_exact_inside_outside_and_on_degenerate_clouds() {
        // A sphere's surface (like a rendered view's points) and queries near and far.
        let mut state = 12345u64;
        let mut uniform = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) as f32
        };
        let sphere: Vec<Vec3> = (0..5000)
            .map(|_| {
                let (u, v) = (uniform() * std::f32::consts::TAU, uniform() * 2.0 - 1.0);
                let s = (1.0 - v * v).sqrt();
                [s * u.cos(), s * u.sin(), v]
            })
            .collect();
        let grid = PointGrid::new(&sphere);
        let queries: Vec<Vec3> = (0..2000)
            .map(|i| {
                let scale = [0.0, 0.5, 0.98, 1.02, 3.0][i % 5];
                let p = sphere[(i * 7) % sphere.len()];
                [p[0] * scale + uniform() * 0.01, p[1] * scale, p[2] * scale - uniform() * 0.01]
            })
            .collect();
        for (i, q) in queries.into_iter().enumerate() {
            assert_eq!(grid.nearest_squared(q), Some(brute(&sphere, q)), "query {q:?}");
            // A bound from any of the points (near or far) changes nothing.
            let bound = squared_distance(sphere[(i * 13) % sphere.len()], q);
            assert_eq!(grid.nearest_squared_within(q, bound), Some(brute(&sphere, q)), "query {q:?} within {bound}");
        }
        let flat: Vec<Vec3> = (0..100).map(|i| [i as f32 * 0.01, 0.5, 0.0]).collect();
        let grid = PointGrid::new(&flat);
        assert_eq!(grid.nearest_squared([0.333, 0.0, 0.2]), Some(brute(&flat, [0.333, 0.0, 0.2])));
        let same = vec![[0.25f32, 0.25, 0.25]; 10];
        assert_eq!(PointGrid::new(&same).nearest_squared([0.0; 3]), Some(brute(&same, [0.0; 3])));
        assert_eq!(PointGrid::new(&[]).nearest_squared([0.0; 3]), None);
    }
}
