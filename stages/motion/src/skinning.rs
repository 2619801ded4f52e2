//! Fixed skinning weights: each query is driven by its K' nearest anchors (Euclidean), with
//! weights the normalized inverse Mahalanobis distances
//!
//! `w_jk = (1 / (d_jk + eps)) / sum_k' (1 / (d_jk' + eps))`,
//! `d_jk^2 = (q - a_k)^T Sigma_k^-1 (q - a_k)`.
//!
//! The covariance is the anchor's local surface frame: `Sigma_k = h_k^2 (I - n n^T) +
//! (rho h_k)^2 n n^T`, with `n` the surface normal at the anchor, `h_k` the anchor's
//! spacing (mean distance to its `spacing_neighbours` nearest anchors) and `rho` =
//! `normal_ratio` < 1. Why: across a thin gap — the upper and lower lip of a closed
//! mouth, an eyelid over the eyeball — two surfaces are close in space but far along
//! the surface, and the offset between them is along the normal. Shrinking the normal
//! axis makes an anchor on one lip reach the other lip's queries only weakly, so the
//! mouth can open; along the surface, `h_k` adapts the falloff to the local anchor
//! density, so the weights do not depend on the draw's K.

use crate::SurfacePoint;
use rhpipe_geometry::kdtree::KdTree;
use rhpipe_geometry::Vec3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SkinningConfig {
    /// K': anchors per query.
    pub neighbours: usize,
    /// rho: the normal axis of the covariance relative to the tangential ones.
    pub normal_ratio: f32,
    /// Anchors averaged into each anchor's spacing h_k.
    pub spacing_neighbours: usize,
}

impl Default for SkinningConfig {
    fn default() -> Self {
        SkinningConfig { neighbours: 10, normal_ratio: 0.5, spacing_neighbours: 6 }
    }
}

/// Per query, K' (anchor index, weight) pairs; weights sum to one.
#[derive(Debug, Clone, PartialEq)]
pub struct Skinning {
    pub neighbours_per_query: usize,
    pub anchors: Vec<u32>,
    pub weights: Vec<f32>,
}

impl Skinning {
    pub fn new(anchors: &[SurfacePoint], queries: &[Vec3], config: SkinningConfig) -> Skinning {
        let positions: Vec<Vec3> = anchors.iter().map(|a| a.position).collect();
        let normals: Vec<Vec3> = anchors.iter().map(|a| a.normal).collect();
        Skinning::of_anchors(&positions, &normals, queries, config)
    }

    /// [`Skinning::new`] from the anchors' positions and normals (all it reads of them).
    pub fn of_anchors(positions: &[Vec3], normals: &[Vec3], queries: &[Vec3], config: SkinningConfig) -> Skinning {
        use rayon::prelude::*;
        let tree = KdTree::new(positions);
        let k = config.neighbours.min(positions.len());
        let spacing: Vec<f32> = positions
            .par_iter()
            .map_init(Vec::new, |out, p| {
                tree.k_nearest(*p, config.spacing_neighbours + 1, out);
                let others = &out[1.min(out.len())..];
                let mean = others.iter().map(|(_, d2)| d2.sqrt()).sum::<f32>() / others.len().max(1) as f32;
                mean.max(1e-6)
            })
            .collect();
        let per_query: Vec<(Vec<u32>, Vec<f32>)> = queries
            .par_iter()
            .map_init(Vec::new, |out, q| {
                tree.k_nearest(*q, k, out);
                let inverse: Vec<f64> = out
                    .iter()
                    .map(|&(a, _)| {
                        let (position, normal) = (positions[a as usize], normals[a as usize]);
                        let d: [f64; 3] = std::array::from_fn(|c| f64::from(q[c]) - f64::from(position[c]));
                        let along =
                            d[0] * f64::from(normal[0]) + d[1] * f64::from(normal[1]) + d[2] * f64::from(normal[2]);
                        let h = f64::from(spacing[a as usize]);
                        let tangential = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] - along * along).max(0.0);
                        let rho = f64::from(config.normal_ratio);
                        let mahalanobis = (tangential / (h * h) + along * along / (rho * rho * h * h)).sqrt();
                        1.0 / (mahalanobis + 1e-6)
                    })
                    .collect();
                let total: f64 = inverse.iter().sum();
                (out.iter().map(|(a, _)| *a).collect(), inverse.iter().map(|w| (w / total) as f32).collect())
            })
            .collect();
        let mut skinning = Skinning {
            neighbours_per_query: k,
            anchors: Vec::with_capacity(queries.len() * k),
            weights: Vec::with_capacity(queries.len() * k),
        };
        for (a, w) in per_query {
            skinning.anchors.extend(a);
            skinning.weights.extend(w);
        }
        skinning
    }

    pub fn queries(&self) -> usize {
        self.anchors.len() / self.neighbours_per_query.max(1)
    }

    /// The (anchor, weight) pairs of query `j`.
    pub fn of(&self, j: usize) -> impl Iterator<Item = (usize, f32)> + '_ {
        let range = j * self.neighbours_per_query..(j + 1) * self.neighbours_per_query;
        self.anchors[range.clone()].iter().zip(&self.weights[range]).map(|(a, w)| (*a as usize, *w))
    }

    /// The inverse map: per anchor, the (query, weight) pairs it drives.
    pub fn driven_by_anchor(&self, anchors: usize) -> Vec<Vec<(u32, f32)>> {
        let mut lists = vec![Vec::new(); anchors];
        for j in 0..self.queries() {
            for (a, w) in self.of(j) {
                lists[a].push((j as u32, w));
            }
        }
        lists
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SurfaceSampler;
    use rhpipe_geometry::{rng::Rng, shapes};

    #[test]
    fn weights_are_normalized_and_favour_the_tangent_plane() {
        let mesh = shapes::icosphere([0.0; 3], 0.5, 3);
        let anchors = SurfaceSampler::new(&mesh).sample(200, &mut Rng::new(3, 0));
        let skin = Skinning::new(&anchors, &mesh.positions, SkinningConfig::default());
        for j in 0..skin.queries() {
            let total: f32 = skin.of(j).map(|(_, w)| w).sum();
            assert!((total - 1.0).abs() < 1e-5);
        }
        // One anchor, two queries at the same Euclidean distance: along the surface and
        // along the normal. The one along the surface must weigh more against a far anchor.
        let a = SurfacePoint { position: [0.0; 3], normal: [0.0, 0.0, 1.0], triangle: 0, barycentric: [0.0; 2] };
        let b = SurfacePoint { position: [1.0, 1.0, 0.0], ..a };
        let skin = Skinning::new(
            &[a, b],
            &[[0.1, 0.0, 0.0], [0.0, 0.0, 0.1]],
            SkinningConfig { neighbours: 2, ..SkinningConfig::default() },
        );
        let w_tangent = skin.of(0).find(|(k, _)| *k == 0).map(|(_, w)| w).unwrap_or(0.0);
        let w_normal = skin.of(1).find(|(k, _)| *k == 0).map(|(_, w)| w).unwrap_or(0.0);
        assert!(w_tangent > w_normal, "{w_tangent} {w_normal}");
    }
}
