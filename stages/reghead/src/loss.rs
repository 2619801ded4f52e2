//! L_rend, the training loss's rendering terms (paper Sec. 3.4): shared by the training
//! step and by a forward-only measure of any method's registration ([`rendering_loss`]),
//! which says whether the loss the network is trained on prefers the registrations that
//! the rendered metrics prefer (issue 34: an optimisation gap, or a loss blind to it).

use crate::config::{ALBEDO, SEGMENTATION};
use crate::neighbourhood::TokenField;
use crate::network::{tensor, to_vec};
use crate::splat::{self, SplatCamera};
use crate::{RegHeadError, SurfaceDistance, TrainConfig};
use rayon::prelude::*;
use rhpipe_geometry::kdtree::KdTree;
use rhpipe_geometry::rng::Rng;
use rhpipe_geometry::{Mesh, Vec3};
use rhpipe_motion::SurfaceSampler;
use tch::{Device, Kind, Tensor};

/// The colours the splats carry: RGB (albedo) then segmentation, from a token field.
pub(crate) fn splat_colours(field: &TokenField, points: &[Vec3]) -> Vec<f32> {
    points
        .par_iter()
        .flat_map_iter(|p| {
            let t = field.query(*p);
            let mut c = t[ALBEDO].to_vec();
            c.extend_from_slice(&t[SEGMENTATION]);
            c
        })
        .collect()
}

/// Isotropic Gaussians of the point-splat renderer: centres (P, 3; the predicted ones carry
/// the network's gradient), colours (P × 5, flat: RGB and the two region probabilities) and
/// widths (P).
pub(crate) struct Splats<'a> {
    pub(crate) points: &'a Tensor,
    pub(crate) colours: &'a [f32],
    pub(crate) sigma: &'a [f32],
}

/// L_rend's terms, each the mean over the cameras: RGB L2, segmentation L2, and LPIPS (only
/// with its network), computed on the predicted splats' images. Their gradient reaches the
/// predicted points through [`RenderingTerms::weighted`].
pub(crate) struct RenderingTerms<'a> {
    pub(crate) rgb: Tensor,
    pub(crate) seg: Tensor,
    pub(crate) lpips: Option<Tensor>,
    predicted: &'a Splats<'a>,
    /// Per camera: the predicted image (a leaf of the terms' graphs when the points need a
    /// gradient) and its render, for the splats' backward pass.
    views: Vec<(Tensor, splat::Splatted)>,
}

pub(crate) fn rendering_terms<'a>(
    lpips: Option<&rhpipe_lpips::Lpips>,
    predicted: &'a Splats<'a>,
    wanted: &Splats,
    cameras: &[SplatCamera],
) -> Result<RenderingTerms<'a>, RegHeadError> {
    let device = predicted.points.device();
    let zero = || Tensor::zeros([], (Kind::Float, device));
    let (mut rgb, mut seg, mut lpips_sum) = (zero(), zero(), lpips.map(|_| zero()));
    let mut views = Vec::with_capacity(cameras.len());
    let channels = (predicted.colours.len() / predicted.sigma.len().max(1)) as i64;
    // The centres' values once for every camera.
    let (predicted_points, wanted_points) = (to_vec(&predicted.points.detach()), to_vec(wanted.points));
    for camera in cameras {
        let image = |rendered: &splat::Splatted| {
            tensor(&rendered.image, &[(camera.size * camera.size) as i64, channels], device)
        };
        let rendered = splat::render(&predicted_points, predicted.colours, predicted.sigma, camera);
        let predicted_image = image(&rendered).set_requires_grad(predicted.points.requires_grad());
        let wanted_image = image(&splat::render(&wanted_points, wanted.colours, wanted.sigma, camera));
        if let (Some(network), Some(sum)) = (lpips, lpips_sum.as_mut()) {
            // (size², 5) -> the RGB channels as a (1, 3, size, size) image.
            let s = camera.size as i64;
            let rgb = |x: &Tensor| x.narrow(1, 0, 3).reshape([s, s, 3]).permute([2, 0, 1]).unsqueeze(0);
            *sum = &*sum + network.f_distances(&rgb(&predicted_image), &rgb(&wanted_image), false)?.sum(Kind::Float);
        }
        let diff = (&predicted_image - wanted_image).square();
        rgb = rgb + diff.narrow(1, 0, 3).mean(Kind::Float);
        seg = seg + diff.narrow(1, 3, 2).mean(Kind::Float);
        views.push((predicted_image, rendered));
    }
    let count = cameras.len().max(1) as f64;
    Ok(RenderingTerms { rgb: rgb / count, seg: seg / count, lpips: lpips_sum.map(|l| l / count), predicted, views })
}

impl RenderingTerms<'_> {
    /// L_rend as training weighs it, `rgb + lambda_seg seg (+ lambda_lpips lpips)`, with
    /// its gradient w.r.t. the predicted points: libtorch's gradient of the images (through
    /// the L2 terms and LPIPS), carried to the points by the splats' own backward pass and
    /// attached as `points . g - (points . g)` (zero, whose gradient is `g`).
    pub(crate) fn weighted(&self, config: &TrainConfig) -> Result<Tensor, RegHeadError> {
        let mut total = &self.rgb + &self.seg * config.lambda_seg;
        if let Some(lpips) = &self.lpips {
            total = total + lpips * config.lambda_lpips;
        }
        let points = self.predicted.points;
        if !points.requires_grad() {
            return Ok(total);
        }
        let images: Vec<&Tensor> = self.views.iter().map(|(image, _)| image).collect();
        let image_grads = Tensor::f_run_backward(&[&total], &images, false, false)?;
        let mut grad = vec![0.0f32; 3 * self.predicted.sigma.len()];
        for ((_, rendered), image_grad) in self.views.iter().zip(&image_grads) {
            let carried = rendered.backward(self.predicted.colours, &to_vec(image_grad));
            grad.iter_mut().zip(carried).for_each(|(sum, g)| *sum += g);
        }
        let attached = (points * tensor(&grad, &[-1, 3], points.device())).sum(Kind::Float);
        Ok(total.detach() + (&attached - attached.detach()))
    }
}

/// `CD(a, b)`, the mean squared distance to the nearest point both ways (PyTorch3D's
/// `chamfer_distance` with its mean reductions), of `a` (carrying a gradient) and the
/// constant `b`, whose values are `b_points`: L_coarse (the coarse anchors against target
/// samples) and, with `train.surface_distance=point`, L_surface ([`surface`]). The nearest
/// neighbours are found on the values (k-d trees, outside autograd): Chamfer's gradient does
/// not flow through its argmin, so the term and its gradient are the dense form's, without
/// its |a| × |b| distance matrix and that matrix's backward pass.
pub(crate) fn chamfer(a: &Tensor, b: &Tensor, b_points: &[Vec3], b_tree: &KdTree) -> Tensor {
    chamfer_to(a, b, b_points, b_tree, None)
}

/// L_surface (rhpipe's, `train.lambda_surface`): the deformed points `a` against the
/// target's surface samples `b` (values `b_points`, face normals `b_normals`) — what visible
/// Chamfer, depth error and normal consistency reward, and what splats of 64² barely see.
/// `train.surface_distance` says how the a-to-b half measures ([`SurfaceDistance`]).
pub(crate) fn surface(
    distance: SurfaceDistance,
    a: &Tensor,
    b: &Tensor,
    b_points: &[Vec3],
    b_tree: &KdTree,
    b_normals: &[Vec3],
) -> Tensor {
    match distance {
        SurfaceDistance::Point => chamfer(a, b, b_points, b_tree),
        SurfaceDistance::Plane => {
            let normals = tensor(&b_normals.iter().flatten().copied().collect::<Vec<_>>(), &[-1, 3], a.device());
            chamfer_to(a, b, b_points, b_tree, Some(&normals))
        }
    }
}

/// [`chamfer`], its a-to-b half along `b`'s normals (the squared distance to the nearest
/// point's tangent plane) where they are given. `b_tree` is a k-d tree over `b_points`, the
/// caller's: a step's target samples are searched by the splats' widths too.
fn chamfer_to(a: &Tensor, b: &Tensor, b_points: &[Vec3], b_tree: &KdTree, b_normals: Option<&Tensor>) -> Tensor {
    let values = to_vec(&a.detach());
    let points: Vec<Vec3> = values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let nearest = |tree: &KdTree, of: &[Vec3]| {
        let index: Vec<i64> = of.par_iter().map(|p| tree.nearest(*p).map_or(0, |(i, _)| i64::from(i))).collect();
        Tensor::from_slice(&index).to_device(a.device())
    };
    let nearest_in_b = nearest(b_tree, &points);
    let nearest_in_a = nearest(&KdTree::new(&points), b_points);
    let one_way = |from: &Tensor, to: &Tensor, index: &Tensor| {
        (from - to.index_select(0, index)).square().sum_dim_intlist(1, false, Kind::Float).mean(Kind::Float)
    };
    let a_to_b = match b_normals {
        None => one_way(a, b, &nearest_in_b),
        Some(normals) => ((a - b.index_select(0, &nearest_in_b)) * normals.index_select(0, &nearest_in_b))
            .sum_dim_intlist(1, false, Kind::Float)
            .square()
            .mean(Kind::Float),
    };
    a_to_b + one_way(b, a, &nearest_in_a)
}

/// One method's registration of one target, as [`rendering_loss`] measures it.
pub struct Registration<'a> {
    /// The registration's neutral (aligned) and its voxel tokens: the splats' colours.
    pub neutral: &'a Mesh,
    pub neutral_field: &'a TokenField,
    /// The method's prediction: the neutral's vertices moved (its triangles are the
    /// neutral's).
    pub prediction: &'a Mesh,
    pub target: &'a Mesh,
    pub target_field: &'a TokenField,
}

/// The loss terms of one registration (unweighted).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderingLoss {
    pub rgb: f64,
    pub seg: f64,
    /// None without an LPIPS network.
    pub lpips: Option<f64>,
    /// L_surface of the carried points (measured whatever `train.lambda_surface` is).
    pub surface: f64,
}

impl RenderingLoss {
    /// L_rend (+ λ_surface L_surface) as training weighs it.
    pub fn total(&self, config: &TrainConfig) -> f64 {
        self.rgb
            + config.lambda_seg * self.seg
            + self.lpips.map_or(0.0, |l| config.lambda_lpips * l)
            + config.lambda_surface * self.surface
    }
}

/// One libtorch thread, for callers that run [`rendering_loss`] in parallel (rayon):
/// libtorch's idle OpenMP workers spin-wait on the cores that work needs.
pub fn one_libtorch_thread() {
    tch::set_num_threads(1);
}

/// L_rend and L_surface of `registration`, forward only, as a training step computes them
/// for a target:
/// `config.queries` points drawn on the neutral and carried to the prediction (same
/// triangle, same barycentric coordinates; in training the network's skinning moves them),
/// their colours and splat scales from the neutral; `config.target_points` samples of the
/// target with its own colours and scales; `views` random cameras of `config.image_size`²
/// in the training step's yaw / pitch ranges. Every draw comes from `rng`, in that order:
/// two methods' registrations of one target given the same stream are splatted under the
/// same cameras against the same target samples.
pub fn rendering_loss(
    config: &TrainConfig,
    lpips: Option<&rhpipe_lpips::Lpips>,
    registration: &Registration,
    views: usize,
    rng: &mut Rng,
) -> Result<RenderingLoss, RegHeadError> {
    let Registration { neutral, neutral_field, prediction, target, target_field } = *registration;
    if prediction.positions.len() != neutral.positions.len() {
        return Err(RegHeadError::Data(
            format!(
                "the prediction ({} vertices) is not its neutral's topology ({} vertices)",
                prediction.positions.len(),
                neutral.positions.len()
            )
            .into(),
        ));
    }
    let on_neutral = SurfaceSampler::new(neutral).sample(config.queries, rng);
    // The neutral's triangles (a decoded prediction may have dropped the ones it collapsed).
    let moved: Vec<Vec3> = on_neutral
        .iter()
        .map(|s| {
            let corners = neutral.triangles[s.triangle as usize].map(|v| prediction.positions[v as usize]);
            rhpipe_motion::sampling::interpolate(corners, s.barycentric)
        })
        .collect();
    let neutral_points: Vec<Vec3> = on_neutral.iter().map(|s| s.position).collect();
    let drawn = SurfaceSampler::new(target).sample(config.target_points, rng);
    let samples: Vec<Vec3> = drawn.iter().map(|s| s.position).collect();
    let normals: Vec<Vec3> = drawn.iter().map(|s| s.normal).collect();
    let cameras: Vec<SplatCamera> = (0..views)
        .map(|_| SplatCamera::orbit(rng.range(-60.0, 60.0), rng.range(-25.0, 25.0), config.image_size))
        .collect();
    let d = Device::Cpu;
    let flat =
        |points: &[Vec3]| tensor(&points.iter().flatten().copied().collect::<Vec<_>>(), &[points.len() as i64, 3], d);
    let (points, wanted_points) = (flat(&moved), flat(&samples));
    let (colours, wanted_colours) =
        (splat_colours(neutral_field, &neutral_points), splat_colours(target_field, &samples));
    let samples_tree = KdTree::new(&samples);
    let (sigma, wanted_sigma) =
        (splat::spacing(&neutral_points, &KdTree::new(&neutral_points)), splat::spacing(&samples, &samples_tree));
    let predicted = Splats { points: &points, colours: &colours, sigma: &sigma };
    let wanted = Splats { points: &wanted_points, colours: &wanted_colours, sigma: &wanted_sigma };
    let terms = tch::no_grad(|| rendering_terms(lpips, &predicted, &wanted, &cameras))?;
    let (rgb, seg, lpips) = (terms.rgb, terms.seg, terms.lpips);
    let surface =
        tch::no_grad(|| surface(config.surface_distance, &points, &wanted_points, &samples, &samples_tree, &normals));
    Ok(RenderingLoss {
        rgb: rgb.double_value(&[]),
        seg: seg.double_value(&[]),
        lpips: lpips.map(|l| l.double_value(&[])),
        surface: surface.double_value(&[]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// PyTorch3D's `chamfer_distance` as it computes it: the whole distance matrix.
    fn dense_chamfer(a: &Tensor, b: &Tensor) -> Tensor {
        let d = (a.unsqueeze(1) - b.unsqueeze(0)).square().sum_dim_intlist(2, false, Kind::Float);
        d.amin(1, false).mean(Kind::Float) + d.amin(0, false).mean(Kind::Float)
    }

    #[test]
    fn the_plane_distance_sees_the_gap_across_the_surface_and_not_along_it() {
        // Target samples on the plane z = 0 (normal +z), a grid 0.1 apart.
        let grid: Vec<Vec3> =
            (0..21 * 21).map(|i| [(i % 21) as f32 * 0.1 - 1.0, (i / 21) as f32 * 0.1 - 1.0, 0.0]).collect();
        let normals = vec![[0.0, 0.0, 1.0]; grid.len()];
        let flat =
            |p: &[Vec3]| tensor(&p.iter().flatten().copied().collect::<Vec<_>>(), &[p.len() as i64, 3], Device::Cpu);
        let target = flat(&grid);
        // The same grid slid along the plane by a third of its spacing, then lifted off it.
        let slid: Vec<Vec3> = grid.iter().map(|p| [p[0] + 0.03, p[1] - 0.03, 0.0]).collect();
        let lifted: Vec<Vec3> = slid.iter().map(|p| [p[0], p[1], 0.02]).collect();
        let distance = |points: &[Vec3], how: SurfaceDistance| {
            let a = flat(points).set_requires_grad(true);
            let value = surface(how, &a, &target, &grid, &KdTree::new(&grid), &normals);
            value.backward();
            (value.double_value(&[]), to_vec(&a.grad()))
        };
        let (point_slid, _) = distance(&slid, SurfaceDistance::Point);
        let (plane_slid, plane_slid_grad) = distance(&slid, SurfaceDistance::Plane);
        let (plane_lifted, plane_lifted_grad) = distance(&lifted, SurfaceDistance::Plane);
        // Both ways the sliding costs 2 * (0.03² + 0.03²) to the point; to the plane only
        // the target-to-query half's 0.0018 remains, and its gradient has no z part.
        assert!((point_slid - 0.0036).abs() < 1e-6, "{point_slid}");
        assert!((plane_slid - 0.0018).abs() < 1e-6, "{plane_slid}");
        assert!(plane_slid_grad.chunks_exact(3).all(|g| g[2].abs() < 1e-9));
        // Lifting adds 0.02² in each half; the query-to-target half's gradient is along z.
        assert!((plane_lifted - (0.0018 + 2.0 * 0.0004)).abs() < 1e-6, "{plane_lifted}");
        let n = grid.len() as f32;
        assert!(plane_lifted_grad.chunks_exact(3).all(|g| (g[2] - 2.0 * 2.0 * 0.02 / n).abs() < 1e-6));
    }

    #[test]
    fn chamfer_by_nearest_neighbours_is_the_dense_chamfer_distance_and_its_gradient() {
        let mut rng = Rng::new(5, 1);
        let mut cloud = |n: usize| -> Vec<Vec3> {
            (0..n).map(|_| [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)]).collect()
        };
        let (a, b) = (cloud(300), cloud(200));
        let flat =
            |p: &[Vec3]| tensor(&p.iter().flatten().copied().collect::<Vec<_>>(), &[p.len() as i64, 3], Device::Cpu);
        let (sparse_a, dense_a) = (flat(&a).set_requires_grad(true), flat(&a).set_requires_grad(true));
        let target = flat(&b);
        let sparse = chamfer(&sparse_a, &target, &b, &KdTree::new(&b));
        let dense = dense_chamfer(&dense_a, &target);
        assert!((sparse.double_value(&[]) - dense.double_value(&[])).abs() < 1e-6);
        sparse.backward();
        dense.backward();
        let gap = (sparse_a.grad() - dense_a.grad()).abs().max().double_value(&[]);
        assert!(gap < 1e-6, "{gap}");
    }
}
