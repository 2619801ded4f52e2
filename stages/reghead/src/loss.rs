//! L_rend, the training loss's rendering terms (paper Sec. 3.4): shared by the training
//! step and by a forward-only measure of any method's registration ([`rendering_loss`]),
//! which says whether the loss the network is trained on prefers the registrations that
//! the rendered metrics prefer (issue 34: an optimisation gap, or a loss blind to it).

use crate::config::{ALBEDO, SEGMENTATION};
use crate::neighbourhood::TokenField;
use crate::network::tensor;
use crate::splat::{self, SplatCamera};
use crate::{RegHeadError, TrainConfig};
use rayon::prelude::*;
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

/// Isotropic Gaussians of the point-splat renderer: centres (P, 3), colours (P, 5: RGB and
/// the two region probabilities) and widths.
pub(crate) struct Splats<'a> {
    pub(crate) points: &'a Tensor,
    pub(crate) colours: &'a Tensor,
    pub(crate) sigma: &'a Tensor,
}

impl Splats<'_> {
    fn render(&self, camera: &SplatCamera) -> Tensor {
        splat::render(self.points, self.colours, self.sigma, camera)
    }
}

/// L_rend's terms, each the mean over `cameras`: RGB L2, segmentation L2, and LPIPS (only
/// with its network).
pub(crate) fn rendering_terms(
    config: &TrainConfig,
    lpips: Option<&rhpipe_lpips::Lpips>,
    predicted: &Splats,
    wanted: &Splats,
    cameras: &[SplatCamera],
) -> Result<(Tensor, Tensor, Option<Tensor>), RegHeadError> {
    let zero = || Tensor::zeros([], (Kind::Float, predicted.points.device()));
    let (mut rgb, mut seg, mut lpips_sum) = (zero(), zero(), lpips.map(|_| zero()));
    for camera in cameras {
        let (predicted, wanted) = (predicted.render(camera), wanted.render(camera));
        if let (Some(network), Some(sum)) = (lpips, lpips_sum.as_mut()) {
            // (size², 5) -> the RGB channels as a (1, 3, size, size) image.
            let s = config.image_size as i64;
            let image = |x: &Tensor| x.narrow(1, 0, 3).reshape([s, s, 3]).permute([2, 0, 1]).unsqueeze(0);
            *sum = &*sum + network.f_distances(&image(&predicted), &image(&wanted), false)?.sum(Kind::Float);
        }
        let diff = (predicted - wanted).square();
        rgb = rgb + diff.narrow(1, 0, 3).mean(Kind::Float);
        seg = seg + diff.narrow(1, 3, 2).mean(Kind::Float);
    }
    let views = cameras.len().max(1) as f64;
    Ok((rgb / views, seg / views, lpips_sum.map(|l| l / views)))
}

/// L_surface (rhpipe's, `train.lambda_surface`): the Chamfer distance of the deformed
/// points to the target's surface samples, both ways (PyTorch3D's `chamfer_distance`, mean
/// reductions) — what visible Chamfer, depth error and normal consistency reward, and what
/// splats of 64² barely see. The nearest neighbours are found on the values (k-d trees,
/// outside autograd): Chamfer's gradient does not flow through its argmin, so the term and
/// its gradient are the dense form's, without its N × P distance matrix.
pub(crate) fn surface_chamfer(deformed: &Tensor, target: &Tensor, target_samples: &[Vec3]) -> Tensor {
    let values = crate::network::to_vec(&deformed.detach());
    let points: Vec<Vec3> = values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let nearest = |tree: &rhpipe_geometry::kdtree::KdTree, of: &[Vec3]| {
        let index: Vec<i64> = of.par_iter().map(|p| tree.nearest(*p).map_or(0, |(i, _)| i64::from(i))).collect();
        Tensor::from_slice(&index).to_device(deformed.device())
    };
    let to_target = nearest(&rhpipe_geometry::kdtree::KdTree::new(target_samples), &points);
    let to_deformed = nearest(&rhpipe_geometry::kdtree::KdTree::new(&points), target_samples);
    let one_way = |from: &Tensor, to: &Tensor, index: &Tensor| {
        (from - to.index_select(0, index)).square().sum_dim_intlist(1, false, Kind::Float).mean(Kind::Float)
    };
    one_way(deformed, target, &to_target) + one_way(target, deformed, &to_deformed)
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
    let samples: Vec<Vec3> =
        SurfaceSampler::new(target).sample(config.target_points, rng).iter().map(|s| s.position).collect();
    let cameras: Vec<SplatCamera> = (0..views)
        .map(|_| SplatCamera::orbit(rng.range(-60.0, 60.0), rng.range(-25.0, 25.0), config.image_size))
        .collect();
    let d = Device::Cpu;
    let flat =
        |points: &[Vec3]| tensor(&points.iter().flatten().copied().collect::<Vec<_>>(), &[points.len() as i64, 3], d);
    let (n, p) = (moved.len() as i64, samples.len() as i64);
    let (points, wanted_points) = (flat(&moved), flat(&samples));
    let colours = tensor(&splat_colours(neutral_field, &neutral_points), &[n, 5], d);
    let wanted_colours = tensor(&splat_colours(target_field, &samples), &[p, 5], d);
    let (sigma, wanted_sigma) = (splat::spacing(&neutral_points, d), splat::spacing(&samples, d));
    let predicted = Splats { points: &points, colours: &colours, sigma: &sigma };
    let wanted = Splats { points: &wanted_points, colours: &wanted_colours, sigma: &wanted_sigma };
    let (rgb, seg, lpips) = tch::no_grad(|| rendering_terms(config, lpips, &predicted, &wanted, &cameras))?;
    let surface = tch::no_grad(|| surface_chamfer(&points, &wanted_points, &samples));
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

    #[test]
    fn the_surface_term_is_the_dense_chamfer_distance_and_its_gradient() {
        let mut rng = Rng::new(5, 1);
        let mut cloud = |n: usize| -> Vec<Vec3> {
            (0..n).map(|_| [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)]).collect()
        };
        let (a, b) = (cloud(300), cloud(200));
        let flat =
            |p: &[Vec3]| tensor(&p.iter().flatten().copied().collect::<Vec<_>>(), &[p.len() as i64, 3], Device::Cpu);
        let (sparse_a, dense_a) = (flat(&a).set_requires_grad(true), flat(&a).set_requires_grad(true));
        let target = flat(&b);
        let sparse = surface_chamfer(&sparse_a, &target, &b);
        let dense = crate::training::chamfer(&dense_a, &target);
        assert!((sparse.double_value(&[]) - dense.double_value(&[])).abs() < 1e-6);
        sparse.backward();
        dense.backward();
        let gap = (sparse_a.grad() - dense_a.grad()).abs().max().double_value(&[]);
        assert!(gap < 1e-6, "{gap}");
    }
}
