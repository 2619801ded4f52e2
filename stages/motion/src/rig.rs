//! One identity's anchor set-up on its neutral, shared by every target and every method
//! that works in the anchor representation (`optim`, the RegHead network, its training):
//! K anchors, N dense queries and their skinning; the neutral's vertices' skinning on
//! demand ([`Rig::skin`]: registration deforms the vertices, training only the queries, and
//! a neutral has ~3x as many vertices as queries).

use crate::skinning::SkinningConfig;
use crate::{sampling, Skinning, SurfaceSampler};
use rhpipe_geometry::rng::Rng;
use rhpipe_geometry::{Mesh, Vec3};

/// How the anchors and queries are drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigConfig {
    pub anchors: usize,
    pub queries: usize,
    /// The `fixed_anchors` ablation: a seed-free farthest-point layout.
    pub fixed_anchors: bool,
    pub skinning: SkinningConfig,
}

pub struct Rig {
    pub anchors: Vec<Vec3>,
    /// The anchors' surface normals (the network's anchor frame).
    pub anchor_normals: Vec<Vec3>,
    pub queries: Vec<Vec3>,
    pub query_skinning: Skinning,
    /// The skinning's config, for [`Rig::skin`].
    skinning: SkinningConfig,
}

impl Rig {
    /// Anchors then queries drawn from `rng`; the fixed layout draws its dense candidates
    /// from `fixed_stream` (seed 0) instead, so it does not depend on the seed.
    pub fn new(neutral: &Mesh, config: &RigConfig, rng: &mut Rng, fixed_stream: u64) -> Rig {
        let sampler = SurfaceSampler::new(neutral);
        let anchors = if config.fixed_anchors {
            let dense = sampler.sample(config.anchors * 8, &mut Rng::new(0, fixed_stream));
            sampling::farthest_points(&dense, config.anchors)
        } else {
            sampler.sample(config.anchors, rng)
        };
        let queries: Vec<Vec3> = sampler.sample(config.queries, rng).iter().map(|s| s.position).collect();
        Rig {
            query_skinning: Skinning::new(&anchors, &queries, config.skinning),
            anchor_normals: anchors.iter().map(|a| a.normal).collect(),
            anchors: anchors.iter().map(|a| a.position).collect(),
            queries,
            skinning: config.skinning,
        }
    }

    /// The skinning of `points` (the neutral's vertices) to the anchors, as the queries'.
    pub fn skin(&self, points: &[Vec3]) -> Skinning {
        Skinning::of_anchors(&self.anchors, &self.anchor_normals, points, self.skinning)
    }
}
