//! The voxelizer against a brute-force reference: every voxel of the grid against every
//! triangle, by clipping the triangle to the voxel's cube (Sutherland-Hodgman) — another
//! exact test than the separating axes the voxelizer uses.

use rhpipe_geometry::voxel::{centre, voxelize, GRID, VOXEL};

type D3 = [f64; 3];

fn clipped_is_nonempty(tri: [D3; 3], c: D3, half: f64) -> bool {
    let mut poly: Vec<D3> = tri.to_vec();
    for axis in 0..3 {
        for sign in [-1.0, 1.0] {
            let limit = c[axis] + sign * half;
            // Inside: sign * (x - limit) <= 0.
            let inside = |p: &D3| sign * (p[axis] - limit) <= 0.0;
            let mut out = Vec::new();
            for i in 0..poly.len() {
                let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
                let (pi, qi) = (inside(&p), inside(&q));
                if pi {
                    out.push(p);
                }
                if pi != qi {
                    let t = (limit - p[axis]) / (q[axis] - p[axis]);
                    out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), p[2] + t * (q[2] - p[2])]);
                }
            }
            poly = out;
            if poly.is_empty() {
                return false;
            }
        }
    }
    true
}

#[test]
fn voxelizer_matches_brute_force_clipping_on_random_meshes() {
    let mut state = 0x1234_5678_9ABC_DEF0u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    for round in 0..3 {
        let mut positions = Vec::new();
        let mut triangles = Vec::new();
        for t in 0..25u32 {
            let base = [next() - 0.5, next() - 0.5, next() - 0.5];
            let size = if t % 5 == 0 { 0.4 } else { 0.06 };
            for _ in 0..3 {
                positions.push([
                    (base[0] + size * (next() - 0.5)) as f32,
                    (base[1] + size * (next() - 0.5)) as f32,
                    (base[2] + size * (next() - 0.5)) as f32,
                ]);
            }
            triangles.push([3 * t, 3 * t + 1, 3 * t + 2]);
        }
        let fast: Vec<(u32, u32)> = voxelize(&positions, &triangles);
        let mut brute = Vec::new();
        for index in 0..(GRID * GRID * GRID) as u32 {
            let c = centre(index).map(f64::from);
            for (t, tri) in triangles.iter().enumerate() {
                let corners = tri.map(|v| positions[v as usize].map(f64::from));
                if clipped_is_nonempty(corners, c, VOXEL / 2.0) {
                    brute.push((index, t as u32));
                }
            }
        }
        brute.sort_unstable();
        assert!(fast.len() > 500, "round {round}: {}", fast.len());
        assert_eq!(fast, brute, "round {round}");
    }
}
