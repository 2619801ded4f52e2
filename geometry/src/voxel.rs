//! TRELLIS-compatible surface voxelization: a 64^3 grid over [-0.5, 0.5]^3 (voxel size
//! 1/64, voxel (i, j, k) centred at (idx + 0.5)/64 - 0.5); a voxel is occupied when a
//! triangle intersects its closed cube, by the exact separating-axis test (Akenine-Möller),
//! in f64. Voxels are identified by their linear index `i + 64 j + 64^2 k`.

use crate::Vec3;

pub const GRID: usize = 64;
pub const VOXEL: f64 = 1.0 / GRID as f64;

pub fn linear(i: usize, j: usize, k: usize) -> u32 {
    (i + GRID * (j + GRID * k)) as u32
}
pub fn unlinear(index: u32) -> [usize; 3] {
    let i = index as usize;
    [i % GRID, (i / GRID) % GRID, i / (GRID * GRID)]
}
pub fn centre(index: u32) -> Vec3 {
    unlinear(index).map(|c| ((c as f64 + 0.5) * VOXEL - 0.5) as f32)
}

type D3 = [f64; 3];

fn d3(p: Vec3) -> D3 {
    p.map(f64::from)
}
fn sub(a: D3, b: D3) -> D3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn cross(a: D3, b: D3) -> D3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
fn dot(a: D3, b: D3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Whether triangle (a, b, c) intersects the axis-aligned box `centre ± half` (closed).
pub fn triangle_box_overlap(centre: D3, half: f64, a: D3, b: D3, c: D3) -> bool {
    let v = [sub(a, centre), sub(b, centre), sub(c, centre)];
    let e = [sub(v[1], v[0]), sub(v[2], v[1]), sub(v[0], v[2])];
    // 9 axes: box edges x triangle edges.
    for edge in &e {
        for axis_index in 0..3 {
            let mut unit = [0.0; 3];
            unit[axis_index] = 1.0;
            let axis = cross(unit, *edge);
            if axis == [0.0; 3] {
                continue;
            }
            let p = v.map(|x| dot(x, axis));
            let r = half * (axis[0].abs() + axis[1].abs() + axis[2].abs());
            let (lo, hi) = (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]));
            if lo > r || hi < -r {
                return false;
            }
        }
    }
    // 3 box face normals.
    for k in 0..3 {
        let (lo, hi) = (v[0][k].min(v[1][k]).min(v[2][k]), v[0][k].max(v[1][k]).max(v[2][k]));
        if lo > half || hi < -half {
            return false;
        }
    }
    // The triangle's plane.
    let n = cross(e[0], e[1]);
    let d = dot(n, v[0]);
    let r = half * (n[0].abs() + n[1].abs() + n[2].abs());
    d.abs() <= r
}

/// For every triangle, the occupied voxels it intersects: (voxel, triangle) pairs, sorted.
pub fn voxelize(positions: &[Vec3], triangles: &[[u32; 3]]) -> Vec<(u32, u32)> {
    use rayon::prelude::*;
    let mut pairs: Vec<(u32, u32)> = triangles
        .par_iter()
        .enumerate()
        .flat_map_iter(|(t, tri)| {
            let [a, b, c] = tri.map(|v| d3(positions[v as usize]));
            let cell = |x: f64| ((x + 0.5) / VOXEL).floor();
            let lo: Vec<usize> =
                (0..3).map(|k| cell(a[k].min(b[k]).min(c[k])).clamp(0.0, GRID as f64 - 1.0) as usize).collect();
            let hi: Vec<usize> =
                (0..3).map(|k| cell(a[k].max(b[k]).max(c[k])).clamp(0.0, GRID as f64 - 1.0) as usize).collect();
            let outside = (0..3).any(|k| a[k].max(b[k]).max(c[k]) < -0.5 || a[k].min(b[k]).min(c[k]) > 0.5);
            let mut found = Vec::new();
            if !outside {
                for k in lo[2]..=hi[2] {
                    for j in lo[1]..=hi[1] {
                        for i in lo[0]..=hi[0] {
                            let index = linear(i, j, k);
                            if triangle_box_overlap(d3(centre(index)), VOXEL / 2.0, a, b, c) {
                                found.push((index, t as u32));
                            }
                        }
                    }
                }
            }
            found.into_iter()
        })
        .collect();
    pairs.sort_unstable();
    pairs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centres_follow_trellis() {
        assert_eq!(centre(linear(0, 0, 0)), [(0.5 / 64.0 - 0.5) as f32; 3]);
        assert_eq!(unlinear(linear(3, 7, 63)), [3, 7, 63]);
    }

    #[test]
    fn overlap_basics() {
        let c = [0.0; 3];
        // A triangle through the box, one beside it, one grazing a face.
        assert!(triangle_box_overlap(c, 0.5, [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]));
        assert!(!triangle_box_overlap(c, 0.5, [0.6, 0.6, 0.0], [1.0, 0.6, 0.0], [0.6, 1.0, 0.0]));
        assert!(triangle_box_overlap(c, 0.5, [0.5, -1.0, -1.0], [0.5, 1.0, -1.0], [0.5, 0.0, 1.0]));
        // The plane misses the box though the projections overlap.
        assert!(!triangle_box_overlap(c, 0.5, [-2.0, -2.0, 1.2], [2.0, -2.0, 1.2], [0.0, 2.0, 1.2]));
    }
}

/// Sparse per-voxel features with trilinear interpolation between voxel centres, for
/// sampling the field at any point (registration's anchor tokens). Missing neighbours are
/// skipped and the weights of the present ones renormalized (a validity-aware blend).
///
/// The index is the grid's occupancy, one bit per voxel, with the count of occupied voxels
/// before each 64-bit word: a voxel's row is its rank among the occupied ones (a prefix and
/// one popcount), its features stored in voxel order. 48 KB per field whatever its size —
/// smaller than a hash map of a head's ~15k surface voxels — and a lookup without hashing:
/// the network's local matcher makes tens of millions per identity (BENCHMARKS.md).
#[derive(Debug, Clone)]
pub struct VoxelField {
    occupied: Vec<u64>,
    before: Vec<u32>,
    /// Row `rank` holds the features of the `rank`-th occupied voxel (in index order).
    features: Vec<f32>,
    /// The voxels in the order they were given.
    given: Vec<u32>,
    pub channels: usize,
}

const WORDS: usize = GRID * GRID * GRID / 64;

impl VoxelField {
    /// `voxels` (linear indices) with `channels` features each, row-major in `features`. A
    /// voxel given twice keeps its last row; indices outside the grid are not stored (no
    /// cell can reach them).
    pub fn new(voxels: &[u32], features: Vec<f32>, channels: usize) -> VoxelField {
        let mut rows: Vec<(u32, usize)> =
            voxels.iter().enumerate().filter(|(_, v)| (**v as usize) < WORDS * 64).map(|(row, v)| (*v, row)).collect();
        // By voxel, the last given row first: `dedup_by_key` then keeps it.
        rows.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(b.1.cmp(&a.1)));
        rows.dedup_by_key(|r| r.0);
        let mut occupied = vec![0u64; WORDS];
        let mut sorted = Vec::with_capacity(rows.len() * channels);
        for &(v, row) in &rows {
            occupied[v as usize / 64] |= 1 << (v % 64);
            sorted.extend_from_slice(&features[row * channels..(row + 1) * channels]);
        }
        let mut before = Vec::with_capacity(WORDS);
        let mut count = 0u32;
        for word in &occupied {
            before.push(count);
            count += word.count_ones();
        }
        rows.sort_unstable_by_key(|r| r.1);
        VoxelField { occupied, before, features: sorted, given: rows.into_iter().map(|r| r.0).collect(), channels }
    }

    /// The row of an occupied voxel in `values`.
    pub fn row(&self, voxel: u32) -> Option<usize> {
        let (word, bit) = (voxel as usize / 64, voxel % 64);
        let bits = *self.occupied.get(word)?;
        (bits >> bit & 1 == 1).then(|| self.before[word] as usize + (bits & ((1u64 << bit) - 1)).count_ones() as usize)
    }

    /// The features stored at one voxel (linear index), if it is occupied.
    pub fn at(&self, voxel: u32) -> Option<&[f32]> {
        self.row(voxel).map(|row| &self.features[row * self.channels..(row + 1) * self.channels])
    }

    /// Every occupied voxel's features, `channels` per row, rows in voxel-index order.
    pub fn values(&self) -> &[f32] {
        &self.features
    }

    /// The occupied voxels, in the order they were given.
    pub fn voxels(&self) -> Vec<u32> {
        self.given.clone()
    }

    /// The trilinear interpolation of the occupied voxels' features at `p` (world
    /// coordinates), over the occupied corners only (renormalised); zeros where none is.
    pub fn query(&self, p: Vec3) -> Vec<f32> {
        let mut out = vec![0.0f32; self.channels];
        self.query_into(p, &mut out);
        out
    }

    /// [`VoxelField::query`] into `out` (`channels` long), for callers that query millions
    /// of points (a render's every hit pixel) and would otherwise allocate per point.
    pub fn query_into(&self, p: Vec3, out: &mut [f32]) {
        let g = p.map(|x| (f64::from(x) + 0.5) / VOXEL - 0.5); // in voxel-centre coordinates
        let base = g.map(floor);
        let frac = [g[0] - base[0], g[1] - base[1], g[2] - base[2]];
        out.fill(0.0);
        let mut total = 0.0f64;
        for corner in 0..8 {
            let offset = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
            // Weight first: at a voxel centre seven corners weigh nothing and need no lookup.
            let w: f64 = (0..3).map(|k| if offset[k] == 1 { frac[k] } else { 1.0 - frac[k] }).product();
            if w <= 0.0 {
                continue;
            }
            let cell: [i64; 3] = std::array::from_fn(|k| base[k] as i64 + offset[k] as i64);
            if cell.iter().any(|c| *c < 0 || *c >= GRID as i64) {
                continue;
            }
            let Some(row) = self.row(linear(cell[0] as usize, cell[1] as usize, cell[2] as usize)) else { continue };
            total += w;
            for (c, o) in out.iter_mut().enumerate() {
                *o += (w * f64::from(self.features[row * self.channels + c])) as f32;
            }
        }
        if total > 0.0 {
            out.iter_mut().for_each(|o| *o = (f64::from(*o) / total) as f32);
        }
    }
}

/// `f64::floor` without the C library call the baseline x86-64 target makes for it (no
/// SSE4.1 `roundsd`): the same value for every finite `x` below 2^63 in magnitude, which
/// voxel coordinates are.
fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

#[cfg(test)]
mod field_tests {
    use super::*;

    #[test]
    fn trilinear_between_centres_and_validity_aware() {
        let a = linear(10, 10, 10);
        let b = linear(11, 10, 10);
        let field = VoxelField::new(&[a, b], vec![0.0, 1.0], 1);
        let (ca, cb) = (centre(a), centre(b));
        let mid = [(ca[0] + cb[0]) / 2.0, ca[1], ca[2]];
        assert!((field.query(mid)[0] - 0.5).abs() < 1e-5);
        assert!((field.query(ca)[0] - 0.0).abs() < 1e-6 && (field.query(cb)[0] - 1.0).abs() < 1e-5);
        // Off-axis, only present voxels count: still between 0 and 1.
        let off = [mid[0], mid[1] + 0.3 / 64.0, mid[2]];
        assert!((field.query(off)[0] - 0.5).abs() < 1e-5);
        assert_eq!(field.query([0.4, 0.4, 0.4]), vec![0.0]);
    }

    /// The rank index answers as a map from voxel to its last given row would.
    #[test]
    fn the_rank_index_is_a_map() {
        let mut rng = crate::rng::Rng::new(3, 0);
        let mut voxels: Vec<u32> = (0..5000).map(|_| rng.below(GRID * GRID * GRID) as u32).collect();
        voxels.extend([0, (GRID * GRID * GRID - 1) as u32, voxels[7], u32::MAX]);
        let features: Vec<f32> = (0..voxels.len() * 2).map(|i| i as f32).collect();
        let field = VoxelField::new(&voxels, features.clone(), 2);
        let mut map = std::collections::BTreeMap::new();
        for (row, v) in voxels.iter().enumerate().filter(|(_, v)| (**v as usize) < GRID * GRID * GRID) {
            map.insert(*v, row);
        }
        for v in (0..(GRID * GRID * GRID) as u32).step_by(7).chain(voxels.iter().copied()) {
            assert_eq!(field.at(v), map.get(&v).map(|&r| &features[r * 2..r * 2 + 2]), "voxel {v}");
        }
        let mut given: Vec<(usize, u32)> = map.iter().map(|(v, r)| (*r, *v)).collect();
        given.sort_unstable();
        assert_eq!(field.voxels(), given.into_iter().map(|(_, v)| v).collect::<Vec<_>>());
    }
}
