//! The stochastic-anchor motion representation of RegHead (paper Sec. 3.2), shared by every
//! registration method — the non-learned ones here and the learned network later:
//!
//! - [`rig`]: one identity's anchors, queries and skinning, shared by every method.
//! - [`sampling`]: K anchors and N dense query points drawn on the neutral surface,
//!   area-weighted and seeded (or a fixed farthest-point layout for the ablation).
//! - [`skinning`]: each query driven by its K' nearest anchors with fixed weights, the
//!   normalized inverse Mahalanobis distances under each anchor's surface-frame covariance.
//! - [`PivotedSimilarity`]: the per-anchor transform `phi(q) = s R (q - a) + a + t`, and the
//!   coarse-then-residual composition of the paper's two matching stages.
//! - [`deform`]: linear blend skinning of points by the anchors' transforms.
//! - [`optim`]: a coarse-to-fine non-rigid registration in this representation (the
//!   `optim` method): closest-point + feature correspondences, per-anchor weighted
//!   Procrustes, an embedded-deformation (as-rigid-as-possible) smoothness term.

pub mod optim;
pub mod rig;
pub mod sampling;
pub mod skinning;

use rhpipe_geometry::Vec3;
pub use rig::{Rig, RigConfig};
pub use sampling::{SurfacePoint, SurfaceSampler};
pub use skinning::Skinning;

/// A similarity transform pivoted about its anchor `a`: `phi(q) = s R (q - a) + a + t`.
/// The identity (s = 1, R = I, t = 0) leaves every point exactly where it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PivotedSimilarity {
    pub scale: f64,
    /// Row-major rotation.
    pub rotation: [[f64; 3]; 3],
    /// The anchor's own displacement: `phi(a) = a + t`.
    pub translation: [f64; 3],
}

impl PivotedSimilarity {
    pub const IDENTITY: PivotedSimilarity = PivotedSimilarity {
        scale: 1.0,
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
    };

    /// A global similarity `x -> s R x + t` seen from the pivot `anchor`.
    pub fn from_global(global: &rhpipe_geometry::Similarity, anchor: Vec3) -> PivotedSimilarity {
        let moved = global.apply(anchor);
        PivotedSimilarity {
            scale: global.scale,
            rotation: global.rotation,
            translation: std::array::from_fn(|k| f64::from(moved[k]) - f64::from(anchor[k])),
        }
    }

    /// The displacement `phi(q) - q`, computed as `(s R - I)(q - a) + t` so that the
    /// identity gives exactly zero (no `(q - a) + a` round-off).
    pub fn displacement(&self, anchor: Vec3, q: Vec3) -> [f64; 3] {
        let d: [f64; 3] = std::array::from_fn(|k| f64::from(q[k]) - f64::from(anchor[k]));
        std::array::from_fn(|r| {
            let rotated =
                self.scale * (self.rotation[r][0] * d[0] + self.rotation[r][1] * d[1] + self.rotation[r][2] * d[2]);
            (rotated - d[r]) + self.translation[r]
        })
    }

    /// `residual ∘ self`: the residual is pivoted about the coarsely moved anchor
    /// `a + t0`; the composition, pivoted about `a`, is (s_r s_0, R_r R_0, t_0 + t_r):
    /// `s_r R_r (s_0 R_0 (q - a) + a + t_0 - (a + t_0)) + (a + t_0) + t_r`.
    pub fn then(&self, residual: &PivotedSimilarity) -> PivotedSimilarity {
        let mut rotation = [[0.0; 3]; 3];
        for (r, row) in rotation.iter_mut().enumerate() {
            for (c, value) in row.iter_mut().enumerate() {
                *value = (0..3).map(|k| residual.rotation[r][k] * self.rotation[k][c]).sum();
            }
        }
        PivotedSimilarity {
            scale: self.scale * residual.scale,
            rotation,
            translation: std::array::from_fn(|k| self.translation[k] + residual.translation[k]),
        }
    }

    /// 13 numbers: scale, the rotation row-major, the translation (the Parquet layout).
    pub fn to_row(&self) -> [f32; 13] {
        let mut row = [0.0f32; 13];
        row[0] = self.scale as f32;
        for r in 0..3 {
            for c in 0..3 {
                row[1 + 3 * r + c] = self.rotation[r][c] as f32;
            }
            row[10 + r] = self.translation[r] as f32;
        }
        row
    }
}

/// Linear blend skinning: `q_hat = sum_k w_qk phi_k(q)`, evaluated as `q + sum_k w_qk
/// (phi_k(q) - q)` (the same for weights summing to one, and exact for identities).
pub fn deform(points: &[Vec3], skinning: &Skinning, anchors: &[Vec3], transforms: &[PivotedSimilarity]) -> Vec<Vec3> {
    use rayon::prelude::*;
    points.par_iter().enumerate().map(|(j, q)| blend(*q, skinning.of(j), anchors, transforms)).collect()
}

/// One point of [`deform`]: `q` moved by its (anchor, weight) pairs.
pub fn blend(
    q: Vec3,
    weights: impl Iterator<Item = (usize, f32)>,
    anchors: &[Vec3],
    transforms: &[PivotedSimilarity],
) -> Vec3 {
    let mut d = [0.0f64; 3];
    for (k, w) in weights {
        let dk = transforms[k].displacement(anchors[k], q);
        for c in 0..3 {
            d[c] += f64::from(w) * dk[c];
        }
    }
    std::array::from_fn(|c| (f64::from(q[c]) + d[c]) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhpipe_geometry::{shapes, Similarity};

    fn setup() -> (rhpipe_geometry::Mesh, Vec<Vec3>, Skinning) {
        let mesh = shapes::icosphere([0.1, -0.05, 0.02], 0.4, 4);
        let sampler = SurfaceSampler::new(&mesh);
        let anchors: Vec<SurfacePoint> = sampler.sample(300, &mut rhpipe_geometry::rng::Rng::new(11, 0));
        let skin = Skinning::new(&anchors, &mesh.positions, skinning::SkinningConfig::default());
        (mesh, anchors.iter().map(|a| a.position).collect(), skin)
    }

    #[test]
    fn identity_transforms_leave_points_exactly() {
        let (mesh, anchors, skin) = setup();
        let out = deform(&mesh.positions, &skin, &anchors, &vec![PivotedSimilarity::IDENTITY; anchors.len()]);
        assert_eq!(out, mesh.positions);
    }

    #[test]
    fn one_global_motion_moves_the_mesh_rigidly() {
        let (mesh, anchors, skin) = setup();
        let (s, c) = 0.4f64.sin_cos();
        let global = Similarity {
            scale: 1.0,
            rotation: [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
            translation: [0.05, -0.02, 0.1],
        };
        let transforms: Vec<_> = anchors.iter().map(|a| PivotedSimilarity::from_global(&global, *a)).collect();
        let out = deform(&mesh.positions, &skin, &anchors, &transforms);
        for (p, q) in mesh.positions.iter().zip(&out) {
            let expected = global.apply(*p);
            for k in 0..3 {
                assert!((expected[k] - q[k]).abs() < 1e-5, "{expected:?} vs {q:?}");
            }
        }
    }

    #[test]
    fn coarse_then_residual_equals_applying_both() {
        let a = [0.2f32, 0.1, -0.3];
        let (s, c) = 0.3f64.sin_cos();
        let coarse = PivotedSimilarity {
            scale: 1.1,
            rotation: [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.01, 0.02, -0.03],
        };
        let residual = PivotedSimilarity {
            scale: 0.95,
            rotation: [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
            translation: [-0.02, 0.0, 0.01],
        };
        let q = [0.25f32, 0.0, -0.2];
        let step = coarse.displacement(a, q);
        let moved: Vec3 = std::array::from_fn(|k| (f64::from(q[k]) + step[k]) as f32);
        let moved_anchor: Vec3 = std::array::from_fn(|k| (f64::from(a[k]) + coarse.translation[k]) as f32);
        let second = residual.displacement(moved_anchor, moved);
        let both = coarse.then(&residual).displacement(a, q);
        for k in 0..3 {
            assert!((f64::from(moved[k]) + second[k] - (f64::from(q[k]) + both[k])).abs() < 1e-6);
        }
    }
}
