//! The live blend: a character's vertices and normals at a frame's weights, into buffers
//! reused from frame to frame. The deltas are made once (a mesh clone per frame, texture and
//! all, is what made the naive path ~10x slower than numpy), vertices in parallel chunks.
//! The same arithmetic as `BlendshapeSet::blend` (`v0 + Σ_t w_t (v_t − v0)`, targets in
//! order), so the result is bit for bit the same.

use rayon::prelude::*;
use rhpipe_geometry::{Mesh, Vec3};

/// Vertices per parallel task: large enough that scheduling is noise.
const CHUNK: usize = 1024;

pub struct Blender {
    base: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    /// Per target, `v_t − v0` per vertex, flat (x, y, z, x, ...): one vectorised axpy each.
    deltas: Vec<Vec<f32>>,
}

impl Blender {
    /// `targets` in the weights' order, each with the neutral's vertex count.
    pub fn new(neutral: &Mesh, targets: &[&Mesh]) -> Result<Blender, String> {
        let n = neutral.positions.len();
        let deltas = targets
            .iter()
            .enumerate()
            .map(|(t, target)| {
                if target.positions.len() != n {
                    return Err(format!("target {t} has {} vertices, the neutral {n}", target.positions.len()));
                }
                Ok(target
                    .positions
                    .iter()
                    .zip(&neutral.positions)
                    .flat_map(|(p, q)| [p[0] - q[0], p[1] - q[1], p[2] - q[2]])
                    .collect())
            })
            .collect::<Result<_, _>>()?;
        Ok(Blender { base: neutral.positions.clone(), triangles: neutral.triangles.clone(), deltas })
    }

    pub fn vertices(&self) -> usize {
        self.base.len()
    }

    /// The vertices at `weights` (one per target) into `out`.
    pub fn positions_into(&self, weights: &[f32], out: &mut Vec<Vec3>) {
        out.clear();
        out.extend_from_slice(&self.base);
        out.as_flattened_mut().par_chunks_mut(3 * CHUNK).enumerate().for_each(|(c, chunk)| {
            let range = 3 * c * CHUNK..3 * c * CHUNK + chunk.len();
            for (delta, &w) in self.deltas.iter().zip(weights) {
                for (p, d) in chunk.iter_mut().zip(&delta[range.clone()]) {
                    *p += w * d;
                }
            }
        });
    }

    /// Area-weighted vertex normals of `positions` into `out` (as `Mesh::compute_normals`).
    pub fn normals_into(&self, positions: &[Vec3], out: &mut Vec<Vec3>) {
        rhpipe_geometry::mesh::vertex_normals_into(positions, &self.triangles, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_live_blend_is_the_reference_blend_bit_for_bit() {
        let neutral = rhpipe_geometry::shapes::icosphere([0.0; 3], 1.0, 5);
        let targets: Vec<Mesh> = (0..3)
            .map(|t| {
                let positions = neutral
                    .positions
                    .iter()
                    .map(|p| [p[0] * (1.0 + 0.1 * t as f32 * p[1]), p[1], p[2] + 0.01 * t as f32])
                    .collect();
                neutral.with_positions(positions)
            })
            .collect();
        let weights = [0.3f32, -0.7, 1.0];
        // BlendshapeSet::blend's arithmetic, written out.
        let mut reference = neutral.positions.clone();
        for (target, w) in targets.iter().zip(weights) {
            for (p, (t, v0)) in reference.iter_mut().zip(target.positions.iter().zip(&neutral.positions)) {
                for k in 0..3 {
                    p[k] += w * (t[k] - v0[k]);
                }
            }
        }
        let reference = neutral.with_positions(reference);
        let blender = Blender::new(&neutral, &targets.iter().collect::<Vec<_>>()).unwrap();
        let (mut positions, mut normals) = (Vec::new(), Vec::new());
        blender.positions_into(&weights, &mut positions);
        blender.normals_into(&positions, &mut normals);
        assert_eq!(positions, reference.positions);
        assert_eq!(normals, reference.normals);
    }
}
