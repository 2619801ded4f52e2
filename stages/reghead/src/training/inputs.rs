//! A training step's inputs: what it reads from the set and draws from its stream before
//! the network runs. They depend on the set and `(seed, step)` alone, not on the
//! parameters, so [`super::Trainer::train`] makes the next step's during this one.

use crate::loss::splat_colours;
use crate::neighbourhood::TokenField;
use crate::network::anchor_graph;
use crate::splat::{self, SplatCamera};
use crate::training_set::{Shape, TrainingSet};
use crate::{RegHeadError, TrainConfig};
use rayon::prelude::*;
use rhpipe_geometry::kdtree::KdTree;
use rhpipe_geometry::rng::Rng;
use rhpipe_geometry::Vec3;
use rhpipe_motion::skinning::SkinningConfig;
use rhpipe_motion::{Rig, RigConfig, SurfaceSampler};

/// What step `step` reads and draws before the network runs, from `set` and the stream
/// `(seed, step)` alone: the identity, its rig, three distinct targets (fewer when it has
/// fewer) and every target's draws, made first from the one stream in a fixed order
/// (global tokens, surface samples, cameras, L_coarse's picks), so that running the targets
/// in parallel draws what running them one by one did.
pub(super) fn prepare(
    config: &TrainConfig,
    set: &(impl TrainingSet + ?Sized),
    step: usize,
) -> Result<Prepared, RegHeadError> {
    let started = std::time::Instant::now();
    let mut rng = Rng::new(config.seed, 1 + step as u64);
    let picked = rng.below(set.len());
    let neutral = set.neutral(picked)?;
    let rig_config = RigConfig {
        anchors: config.anchors,
        queries: config.queries,
        fixed_anchors: config.fixed_anchors,
        skinning: SkinningConfig::default(),
    };
    // The fixed-anchors ablation's layout depends on the identity only.
    let fixed_stream = rhpipe_geometry::rng::stream_of(set.name(picked));
    let rig = Rig::new(&neutral.mesh, &rig_config, &mut rng, fixed_stream);
    let graph = anchor_graph(&rig.anchors, config.model.graph_neighbours);
    let k = rig.anchors.len();
    let mut order: Vec<usize> = (0..set.targets(picked)).collect();
    let take = config.targets_per_step.min(order.len());
    for i in 0..take {
        let j = i + rng.below(order.len() - i);
        order.swap(i, j);
    }
    let shapes: Vec<Shape> = order[..take].par_iter().map(|&t| set.target(picked, t)).collect::<Result<_, _>>()?;
    let mut targets = Vec::with_capacity(take);
    for Shape { mesh, field } in shapes {
        let global = field.draw_global(config.model.global_tokens, &mut rng);
        let drawn = SurfaceSampler::new(mesh.as_ref()).sample(config.target_points, &mut rng);
        let samples: Vec<Vec3> = drawn.iter().map(|s| s.position).collect();
        let normals = drawn.iter().map(|s| s.normal).collect();
        let cameras = (0..config.views)
            .map(|_| SplatCamera::orbit(rng.range(-60.0, 60.0), rng.range(-25.0, 25.0), config.image_size))
            .collect();
        let picks = (0..k).map(|_| samples[rng.below(samples.len())]).collect();
        let tree = KdTree::new(&samples);
        let (colours, sigma) = (splat_colours(&field, &samples), splat::spacing(&samples, &tree));
        targets.push(TargetDraws {
            field: field.into_owned(),
            global,
            samples,
            tree,
            normals,
            cameras,
            picks,
            colours,
            sigma,
        });
    }
    Ok(Prepared {
        query_colours: splat_colours(&neutral.field, &rig.queries),
        query_sigma: splat::spacing(&rig.queries, &KdTree::new(&rig.queries)),
        neutral_field: neutral.field.into_owned(),
        rig,
        graph,
        targets,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// A step's inputs ([`prepare`]), owned: the next step's are made during this one.
pub(super) struct Prepared {
    pub(super) neutral_field: TokenField,
    pub(super) rig: Rig,
    pub(super) graph: Vec<u32>,
    pub(super) query_colours: Vec<f32>,
    pub(super) query_sigma: Vec<f32>,
    pub(super) targets: Vec<TargetDraws>,
    /// How long making them took (the step's `prepare` phase).
    pub(super) seconds: f64,
}

/// One target's draws of a step, its voxel tokens, and its splats' colours and widths.
pub(super) struct TargetDraws {
    pub(super) field: TokenField,
    pub(super) global: Vec<u32>,
    pub(super) samples: Vec<Vec3>,
    /// A k-d tree over `samples`: the splats' widths and L_surface's search.
    pub(super) tree: KdTree,
    /// The samples' face normals (L_surface's planes).
    pub(super) normals: Vec<Vec3>,
    pub(super) cameras: Vec<SplatCamera>,
    /// L_coarse's target points: as many samples as anchors, drawn uniformly.
    pub(super) picks: Vec<Vec3>,
    pub(super) colours: Vec<f32>,
    pub(super) sigma: Vec<f32>,
}
