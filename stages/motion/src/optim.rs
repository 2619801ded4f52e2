//! `optim`: a non-learned coarse-to-fine registration in the anchor representation — the
//! baseline that needs no trained weights. Per target expression:
//!
//! 1. **Global stage** (large support, the paper's global matcher; it catches the jaw):
//!    every anchor's similarity is fitted to the correspondences of all coarse queries
//!    within `coarse_radius` of it, weighted by a smooth falloff (rigid fits).
//! 2. **Local stage** (the paper's local matcher): a residual similarity per anchor, pivoted
//!    about the coarsely moved anchor, fitted to the correspondences of the queries that
//!    anchor drives (weighted by their skinning weights), composed with the coarse one
//!    (`T = dT ∘ T0`).
//!
//! Each iteration: deform the queries by LBS, find a correspondence for each on the
//! target, fit every anchor's transform in closed form (weighted Procrustes, Horn's
//! quaternion method, with scale), then smooth: an embedded-deformation / as-rigid-as-
//! possible term (Sumner et al. 2007) pulls each anchor's displacement towards where its
//! graph neighbours' transforms put it, `t_k <- (1 - l) t_k + l mean_m (phi_m(a_k) - a_k)`.
//!
//! Correspondences: among the dense target samples within the stage's search radius of
//! the deformed query, the one minimising `|x - y|^2 + feature_weight^2 |f_q - f_y|^2`,
//! where the features are the voxel tokens sampled at both points (segmentation eye/mouth
//! and albedo): an eyelid point prefers the lid, not the eyeball right under it, and a
//! textured patch follows its pattern along the surface. The global stage slides along the
//! surface (point-to-point to that match) only where the features beat the nearest point's
//! by more than `slide_evidence`, and is point-to-plane at the nearest point elsewhere; the
//! local stage is point-to-plane throughout, so it only corrects the distance to the
//! surface. Why: a surface alone says nothing about motion along it, and sliding on the
//! noise of the matches is what makes still regions drift. The weight of a match falls off
//! with its cost.
//!
//! Everything is deterministic: fixed iteration counts, per-anchor
//! work in parallel but each anchor's sums in a fixed order.

use crate::{PivotedSimilarity, Skinning};
use rayon::prelude::*;
use rhpipe_geometry::kdtree::KdTree;
use rhpipe_geometry::{Similarity, Vec3};

/// `register.optim:` config section.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Support radius of the global stage, canonical units (the head is 1 across).
    pub coarse_radius: f32,
    /// Every `coarse_stride`-th query takes part in the global stage.
    pub coarse_stride: usize,
    /// Iterations of the global (rigid) stage and of the local (per-anchor) stage.
    pub coarse_iterations: usize,
    pub fine_iterations: usize,
    /// Matches are searched within this radius of the deformed query, per stage.
    pub coarse_search_radius: f32,
    pub fine_search_radius: f32,
    /// Length per unit of feature difference in the matching cost.
    pub feature_weight: f32,
    /// Smoothness weight l of each smoothing round, and rounds per iteration.
    pub smoothness: f64,
    pub smoothing_rounds: usize,
    /// Anchors in each anchor's smoothness neighbourhood.
    pub graph_neighbours: usize,
    /// Global stage: a match slides along the surface (point-to-point to the best feature
    /// match) only when its features beat the nearest point's by more than this (in the
    /// cost's length units); otherwise it is point-to-plane at the nearest point.
    pub slide_evidence: f32,
    /// Local residuals with scale (similarities) or rigid.
    pub fine_scale: bool,
    /// Local matches projected onto the target's tangent plane (point-to-plane): the local
    /// stage then corrects the distance to the surface only and cannot drift along it.
    pub fine_to_plane: bool,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig {
            coarse_radius: 0.15,
            coarse_stride: 8,
            // Re-tuned on heads no table scores (manifests/optim-tuning.yaml, fixture seed
            // 11): GT error 0.01065 at 2 global iterations, 0.01022 at 3, 0.00997 at 4,
            // 0.00967 at 6, every rendered column better too; each iteration adds 15-20% of
            // the time at 2. The gain had not levelled off at 6; the default stops there
            // (1.8x the time of 2). BENCHMARKS.md, "Registration".
            coarse_iterations: 6,
            fine_iterations: 3,
            // Tuned on fixture v3, whose lids and jaw travel 0.1-0.2 head sizes: the matches
            // must reach that far, slide along the surface (`fine_to_plane: false`) and
            // lean on the voxel tokens (the lid's skin vs the iris) to pick the right point.
            // The sweep: BENCHMARKS.md at commit 3dacd3f, "Registration".
            coarse_search_radius: 0.15,
            fine_search_radius: 0.04,
            feature_weight: 0.5,
            smoothness: 0.5,
            smoothing_rounds: 2,
            graph_neighbours: 8,
            slide_evidence: 0.01,
            fine_scale: true,
            fine_to_plane: false,
        }
    }
}

/// The neutral side: anchors, dense queries with their features and skinning.
pub struct Source<'a> {
    pub anchors: &'a [Vec3],
    pub queries: &'a [Vec3],
    /// `features_per_point` values per query.
    pub query_features: &'a [f32],
    pub skinning: &'a Skinning,
}

/// The target expression: dense surface points with their normals, and the same features.
pub struct Target<'a> {
    pub points: &'a [Vec3],
    pub normals: &'a [Vec3],
    pub features: &'a [f32],
}

/// What a registration found: the per-anchor transforms, and the coarse ones they refine.
pub struct Registration {
    pub transforms: Vec<PivotedSimilarity>,
    pub coarse: Vec<PivotedSimilarity>,
}

struct Matcher<'a> {
    tree: KdTree,
    target: &'a Target<'a>,
    features: usize,
    config: OptimConfig,
}

impl Matcher<'_> {
    /// For each (deformed query, feature row): the matched target point and a weight
    /// (0 = no match within `radius`).
    fn correspond(&self, deformed: &[Vec3], feature_rows: &[&[f32]], radius: f32, to_plane: bool) -> Vec<(Vec3, f64)> {
        let fw2 = self.config.feature_weight * self.config.feature_weight;
        let sigma2 = (radius / 2.0) * (radius / 2.0);
        deformed
            .par_iter()
            .zip(feature_rows.par_iter())
            .map_init(Vec::new, |candidates, (x, f)| {
                self.tree.within(*x, radius, candidates);
                // The lowest cost, and the nearest point; ties to the lower index (the tree
                // returns no fixed order).
                let mut best: Option<(f32, u32, f32)> = None;
                let mut nearest: Option<(f32, u32, f32)> = None;
                for &i in candidates.iter() {
                    let y = self.target.points[i as usize];
                    let d = rhpipe_geometry::mesh::sub(y, *x);
                    let g = &self.target.features[i as usize * self.features..(i as usize + 1) * self.features];
                    let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                    let feature = fw2 * f.iter().zip(g).map(|(a, b)| (a - b) * (a - b)).sum::<f32>();
                    if best.is_none_or(|b| (d2 + feature, i) < (b.0, b.1)) {
                        best = Some((d2 + feature, i, feature));
                    }
                    if nearest.is_none_or(|b| (d2, i) < (b.0, b.1)) {
                        nearest = Some((d2, i, feature));
                    }
                }
                let project = |i: u32| -> Vec3 {
                    let (y, n) = (self.target.points[i as usize], self.target.normals[i as usize]);
                    let along = (x[0] - y[0]) * n[0] + (x[1] - y[1]) * n[1] + (x[2] - y[2]) * n[2];
                    [x[0] - along * n[0], x[1] - along * n[1], x[2] - along * n[2]]
                };
                match (best, nearest) {
                    // Far or dissimilar matches count less (Geman-McClure-like falloff).
                    (Some((cost, i, feature)), Some((_, j, nearest_feature))) => {
                        let matched = if to_plane {
                            project(i)
                        } else if nearest_feature - feature > self.config.slide_evidence * self.config.slide_evidence {
                            // The features say the match is elsewhere along the surface: slide.
                            self.target.points[i as usize]
                        } else {
                            // No such evidence: only correct the distance to the surface
                            // (sliding on noise is what makes still regions drift).
                            project(j)
                        };
                        (matched, f64::from(1.0 / (1.0 + cost / sigma2)))
                    }
                    _ => ([0.0; 3], 0.0),
                }
            })
            .collect()
    }
}

/// Fits `target ≈ S(source)` and returns it pivoted about `pivot`; `None` when degenerate.
/// The global stage fits rigid motions (over a large patch a slide along a smooth surface
/// and a scale are hard to tell apart); the local residuals are similarities.
fn fit_pivoted(
    source: &[Vec3],
    target: &[Vec3],
    weights: &[f64],
    pivot: Vec3,
    with_scale: bool,
) -> Option<PivotedSimilarity> {
    let mut s = Similarity::fit(source, target, Some(weights), with_scale)?;
    if !(0.7..=1.4).contains(&s.scale) {
        // A patch this small or one-sided cannot tell scale: fall back to rigid.
        s = Similarity::fit(source, target, Some(weights), false)?;
    }
    Some(PivotedSimilarity::from_global(&s, pivot))
}

/// The anchor graph: each anchor's `k` nearest other anchors.
fn anchor_graph(anchors: &[Vec3], k: usize) -> Vec<Vec<u32>> {
    let tree = KdTree::new(anchors);
    anchors
        .par_iter()
        .map_init(Vec::new, |out, a| {
            tree.k_nearest(*a, k + 1, out);
            out.iter().skip(1).map(|(i, _)| *i).collect()
        })
        .collect()
}

/// The embedded-deformation smoothness rounds on the translations.
fn smooth(transforms: &mut [PivotedSimilarity], anchors: &[Vec3], graph: &[Vec<u32>], config: &OptimConfig) {
    for _ in 0..config.smoothing_rounds {
        let updated: Vec<[f64; 3]> = (0..transforms.len())
            .into_par_iter()
            .map(|k| {
                let neighbours = &graph[k];
                if neighbours.is_empty() {
                    return transforms[k].translation;
                }
                let mut mean = [0.0f64; 3];
                for &m in neighbours {
                    let d = transforms[m as usize].displacement(anchors[m as usize], anchors[k]);
                    for c in 0..3 {
                        mean[c] += d[c] / neighbours.len() as f64;
                    }
                }
                std::array::from_fn(|c| {
                    (1.0 - config.smoothness) * transforms[k].translation[c] + config.smoothness * mean[c]
                })
            })
            .collect();
        for (t, u) in transforms.iter_mut().zip(updated) {
            t.translation = u;
        }
    }
}

/// LBS of the queries `subset` (indices into the source's queries) by `transforms`.
fn deform_subset(source: &Source, subset: &[u32], transforms: &[PivotedSimilarity]) -> Vec<Vec3> {
    subset
        .par_iter()
        .map(|&j| crate::blend(source.queries[j as usize], source.skinning.of(j as usize), source.anchors, transforms))
        .collect()
}

/// The weighted (source, match) pairs of one anchor's fit: `entries` are (point index,
/// weight) into `points` and `matches`; points without a match are left out.
fn fit_pairs(
    entries: impl Iterator<Item = (u32, f64)>,
    points: &[Vec3],
    matches: &[(Vec3, f64)],
) -> (Vec<Vec3>, Vec<Vec3>, Vec<f64>) {
    let (mut src, mut dst, mut w) = (Vec::new(), Vec::new(), Vec::new());
    for (i, weight) in entries {
        let (y, c) = matches[i as usize];
        if c > 0.0 {
            src.push(points[i as usize]);
            dst.push(y);
            w.push(c * weight);
        }
    }
    (src, dst, w)
}

/// Registers the source to the target; deterministic for given inputs.
pub fn register(source: &Source, target: &Target, config: &OptimConfig) -> Registration {
    let matcher = Matcher::new(target, config);
    let graph = anchor_graph(source.anchors, config.graph_neighbours);
    let coarse = global_stage(source, &matcher, &graph, config);
    let transforms = local_stage(source, &matcher, &graph, config, &coarse);
    Registration { transforms, coarse }
}

/// The local stage alone, started from `start` (one transform per anchor, e.g. a network's
/// prediction) in place of the global stage's: refines a registration towards the target
/// surface. Deterministic for given inputs.
pub fn refine(source: &Source, target: &Target, config: &OptimConfig, start: &[PivotedSimilarity]) -> Registration {
    let matcher = Matcher::new(target, config);
    let graph = anchor_graph(source.anchors, config.graph_neighbours);
    let transforms = local_stage(source, &matcher, &graph, config, start);
    Registration { transforms, coarse: start.to_vec() }
}

impl<'a> Matcher<'a> {
    fn new(target: &'a Target<'a>, config: &OptimConfig) -> Self {
        let features = if target.points.is_empty() { 0 } else { target.features.len() / target.points.len() };
        Matcher { tree: KdTree::new(target.points), target, features, config: *config }
    }
}

/// A query's feature row.
fn feature_row<'s>(source: &Source<'s>, features: usize, j: u32) -> &'s [f32] {
    &source.query_features[j as usize * features..(j as usize + 1) * features]
}

/// Global stage: large support around each anchor, from the neutral queries directly.
fn global_stage(
    source: &Source,
    matcher: &Matcher,
    graph: &[Vec<u32>],
    config: &OptimConfig,
) -> Vec<PivotedSimilarity> {
    let anchors = source.anchors;
    let mut transforms = vec![PivotedSimilarity::IDENTITY; anchors.len()];
    let coarse: Vec<u32> = (0..source.queries.len() as u32).step_by(config.coarse_stride.max(1)).collect();
    let coarse_points: Vec<Vec3> = coarse.iter().map(|&j| source.queries[j as usize]).collect();
    let coarse_tree = KdTree::new(&coarse_points);
    let support: Vec<Vec<(u32, f64)>> = anchors
        .par_iter()
        .map_init(Vec::new, |out, a| {
            coarse_tree.within(*a, config.coarse_radius, out);
            out.sort_unstable();
            out.iter()
                .map(|&i| {
                    let d = rhpipe_geometry::mesh::norm(rhpipe_geometry::mesh::sub(coarse_points[i as usize], *a))
                        / config.coarse_radius;
                    (i, f64::from((1.0 - d * d).max(0.0).powi(2)))
                })
                .collect()
        })
        .collect();
    let coarse_rows: Vec<&[f32]> = coarse.iter().map(|&j| feature_row(source, matcher.features, j)).collect();
    for _ in 0..config.coarse_iterations {
        let deformed = deform_subset(source, &coarse, &transforms);
        let matches = matcher.correspond(&deformed, &coarse_rows, config.coarse_search_radius, false);
        transforms = (0..anchors.len())
            .into_par_iter()
            .map(|k| {
                let (src, dst, w) = fit_pairs(support[k].iter().copied(), &coarse_points, &matches);
                fit_pivoted(&src, &dst, &w, anchors[k], false).unwrap_or(transforms[k])
            })
            .collect();
        smooth(&mut transforms, anchors, graph, config);
    }
    transforms
}

/// Local stage: residuals about the coarsely moved anchors, from the coarse positions.
fn local_stage(
    source: &Source,
    matcher: &Matcher,
    graph: &[Vec<u32>],
    config: &OptimConfig,
    coarse_transforms: &[PivotedSimilarity],
) -> Vec<PivotedSimilarity> {
    let anchors = source.anchors;
    let mut transforms = coarse_transforms.to_vec();
    let all: Vec<u32> = (0..source.queries.len() as u32).collect();
    let base = deform_subset(source, &all, coarse_transforms);
    let driven = source.skinning.driven_by_anchor(anchors.len());
    let rows: Vec<&[f32]> = all.iter().map(|&j| feature_row(source, matcher.features, j)).collect();
    for _ in 0..config.fine_iterations {
        let deformed = deform_subset(source, &all, &transforms);
        let matches = matcher.correspond(&deformed, &rows, config.fine_search_radius, config.fine_to_plane);
        transforms = (0..anchors.len())
            .into_par_iter()
            .map(|k| {
                let (src, dst, w) = fit_pairs(driven[k].iter().map(|&(j, skin)| (j, f64::from(skin))), &base, &matches);
                let c0 = coarse_transforms[k];
                let pivot: Vec3 = std::array::from_fn(|i| (f64::from(anchors[k][i]) + c0.translation[i]) as f32);
                fit_pivoted(&src, &dst, &w, pivot, config.fine_scale)
                    .map(|residual| c0.then(&residual))
                    .unwrap_or(transforms[k])
            })
            .collect();
        smooth(&mut transforms, anchors, graph, config);
    }
    transforms
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skinning::SkinningConfig;
    use crate::{deform, SurfaceSampler};
    use rhpipe_geometry::{rng::Rng, shapes};

    /// A known local motion: a bump pushed out on one side.
    fn motion(p: Vec3) -> Vec3 {
        let bump = 0.04 * (-((p[0] - 0.4).powi(2) + p[1].powi(2) + p[2].powi(2)) / 0.03).exp();
        [p[0] + bump, p[1], p[2]]
    }

    /// A sphere with lumps (a sphere alone cannot tell a tangential slide from no motion).
    fn lumpy() -> rhpipe_geometry::Mesh {
        let mut mesh = shapes::icosphere([0.0; 3], 0.4, 5);
        for p in &mut mesh.positions {
            let f = 1.0 + 0.06 * (14.0 * p[0]).sin() * (11.0 * p[1] + 1.0).cos() + 0.05 * (13.0 * p[2]).sin();
            *p = p.map(|c| c * f);
        }
        mesh.compute_normals();
        mesh
    }

    #[test]
    fn recovers_a_known_motion_far_better_than_no_motion() {
        let neutral = lumpy();
        let sampler = SurfaceSampler::new(&neutral);
        let mut rng = Rng::new(5, 0);
        let anchors: Vec<_> = sampler.sample(600, &mut rng);
        let queries: Vec<Vec3> = sampler.sample(6000, &mut rng).iter().map(|s| s.position).collect();
        let skinning = Skinning::new(&anchors, &queries, SkinningConfig::default());
        let mut target = lumpy();
        target.positions = target.positions.iter().map(|p| motion(*p)).collect();
        target.compute_normals();
        let positions: Vec<Vec3> = anchors.iter().map(|a| a.position).collect();
        let source = Source { anchors: &positions, queries: &queries, query_features: &[], skinning: &skinning };
        let target_side = Target { points: &target.positions, normals: &target.normals, features: &[] };
        let vertex_skin = Skinning::new(&anchors, &neutral.positions, SkinningConfig::default());
        // Mean error over the vertices that move (> 5e-3).
        let moving: Vec<usize> = (0..neutral.positions.len())
            .filter(|&i| {
                rhpipe_geometry::mesh::norm(rhpipe_geometry::mesh::sub(
                    motion(neutral.positions[i]),
                    neutral.positions[i],
                )) > 5e-3
            })
            .collect();
        let error = |a: &[Vec3]| {
            moving
                .iter()
                .map(|&i| rhpipe_geometry::mesh::norm(rhpipe_geometry::mesh::sub(a[i], motion(neutral.positions[i]))))
                .sum::<f32>()
                / moving.len() as f32
        };
        let result = register(&source, &target_side, &OptimConfig::default());
        let moved = deform(&neutral.positions, &vertex_skin, &positions, &result.transforms);
        let (before, after) = (error(&neutral.positions), error(&moved));
        assert!(after < 0.4 * before, "mean error {before} -> {after}");
        // Deterministic.
        assert_eq!(register(&source, &target_side, &OptimConfig::default()).transforms, result.transforms);
        // `refine` is the local stage: from the global stage's transforms it gives
        // `register`'s, bit for bit; from no motion at all it still moves towards the target.
        let refined = refine(&source, &target_side, &OptimConfig::default(), &result.coarse);
        assert_eq!((refined.transforms, refined.coarse), (result.transforms.clone(), result.coarse.clone()));
        let still = vec![PivotedSimilarity::IDENTITY; positions.len()];
        let from_still = refine(&source, &target_side, &OptimConfig::default(), &still);
        let moved = deform(&neutral.positions, &vertex_skin, &positions, &from_still.transforms);
        assert!(error(&moved) < 0.8 * before, "local stage alone: mean error {before} -> {}", error(&moved));
    }
}
