//! The differentiable point-splat renderer of the training loss (paper Sec. 3.4: "we render
//! both the predicted points and the target points as isotropic Gaussian splats under
//! randomly sampled camera views [...] All splats use a fixed rotation and opacity; we set
//! the isotropic scale per point based on local point density").
//!
//! Compositing (the paper does not say; this is the choice): each point covers the 5x5
//! pixels around its projection with weight `g = exp(-|pixel - uv|^2 / 2 sigma^2)`, sigma the
//! point's spacing (mean distance to its 4 nearest points) projected to pixels. A pixel's
//! colour is the depth-weighted mean `sum g e^{-(z - z_min)/tau} c / sum g e^{-(z - z_min)/tau}`
//! (a soft z-buffer: the nearest surface dominates, points `tau` behind weigh 1/e), times
//! the coverage `1 - exp(-sum g)` over a black background. Everything is a sum of smooth
//! terms, so gradients reach the point positions through `g` and `z`; `z_min` (per pixel)
//! is a constant of the step. Cameras are the protocol's pinholes (radius 2, 40° vertical
//! field of view, looking at the origin, +Y up, yaw 0 in front of the face).

use rhpipe_geometry::Vec3;
use tch::{Device, Kind, Tensor};

/// Footprint half-width in pixels (5x5).
const REACH: i64 = 2;
/// Soft z-buffer depth scale, canonical units (the head is 1 across).
const TAU: f64 = 0.01;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplatCamera {
    /// Rows: right, up, forward (camera axes in the canonical frame).
    pub axes: [Vec3; 3],
    pub centre: Vec3,
    /// Pixels per unit of x / z.
    pub focal: f32,
    pub size: usize,
}

impl SplatCamera {
    /// The protocol camera at yaw / pitch (degrees), `size`² pixels.
    pub fn orbit(yaw: f32, pitch: f32, size: usize) -> SplatCamera {
        let (a, b) = (yaw.to_radians(), pitch.to_radians());
        let centre = [2.0 * a.sin() * b.cos(), 2.0 * b.sin(), 2.0 * a.cos() * b.cos()];
        let forward = rhpipe_geometry::mesh::normalize(centre.map(|c| -c));
        let right = rhpipe_geometry::mesh::normalize(rhpipe_geometry::mesh::cross(forward, [0.0, 1.0, 0.0]));
        let up = rhpipe_geometry::mesh::cross(right, forward);
        SplatCamera { axes: [right, up, forward], centre, focal: size as f32 / 2.0 / 20f32.to_radians().tan(), size }
    }
}

/// Renders `points` (P, 3) with `colours` (P, C) and world-space splat scales `sigma` (P)
/// into a (size², C) image, row-major from the top-left.
pub fn render(points: &Tensor, colours: &Tensor, sigma: &Tensor, camera: &SplatCamera) -> Tensor {
    let device = points.device();
    let s = camera.size as i64;
    let axes =
        Tensor::from_slice(&camera.axes.iter().flatten().copied().collect::<Vec<f32>>()).view([3, 3]).to_device(device);
    let centre = Tensor::from_slice(&camera.centre).to_device(device);
    let local = (points - centre).matmul(&axes.tr());
    let (x, y, z) = (local.select(1, 0), local.select(1, 1), local.select(1, 2).clamp_min(1e-3));
    let f = f64::from(camera.focal);
    let u = &x / &z * f + (s as f64) / 2.0;
    let v = (s as f64) / 2.0 - &y / &z * f;
    let sigma_px = (sigma * f / &z).clamp(0.5, 3.0);
    // The 5x5 pixels around each point.
    let steps = Tensor::arange_start(-REACH, REACH + 1, (Kind::Float, device));
    let du = steps.view([1, 1, -1]).expand([1, 2 * REACH + 1, 2 * REACH + 1], false).reshape([1, -1]);
    let dv = steps.view([1, -1, 1]).expand([1, 2 * REACH + 1, 2 * REACH + 1], false).reshape([1, -1]);
    let px = u.detach().floor().unsqueeze(1) + du;
    let py = v.detach().floor().unsqueeze(1) + dv;
    let inside = px
        .ge(0.0)
        .logical_and(&px.lt(s as f64))
        .logical_and(&py.ge(0.0))
        .logical_and(&py.lt(s as f64))
        .to_kind(Kind::Float);
    let d2 = (&px + 0.5 - u.unsqueeze(1)).square() + (&py + 0.5 - v.unsqueeze(1)).square();
    let g = (-d2 / (sigma_px.square().unsqueeze(1) * 2.0)).exp() * &inside;
    let pixel = (py.clamp(0.0, (s - 1) as f64) * s as f64 + px.clamp(0.0, (s - 1) as f64)).to_kind(Kind::Int64);
    // Per pixel, the nearest depth among the points that reach it (a constant of the step).
    let depth = z.detach().unsqueeze(1).expand_as(&g).contiguous();
    let covered = inside.gt(0.0);
    let nearest = Tensor::full([s * s], 1e9, (Kind::Float, device)).index_reduce(
        0,
        &pixel.masked_select(&covered),
        &depth.masked_select(&covered),
        "amin",
        true,
    );
    let behind = ((z.unsqueeze(1) - nearest.index_select(0, &pixel.view([-1])).view_as(&g)) / TAU).clamp(0.0, 50.0);
    let w = &g * (-behind).exp();
    let flat = pixel.view([-1]);
    let c = colours.size()[1];
    let numerator = Tensor::zeros([s * s, c], (Kind::Float, device)).index_add(
        0,
        &flat,
        &(w.unsqueeze(-1) * colours.unsqueeze(1)).view([-1, c]),
    );
    let denominator = Tensor::zeros([s * s], (Kind::Float, device)).index_add(0, &flat, &w.view([-1]));
    let coverage = Tensor::zeros([s * s], (Kind::Float, device)).index_add(0, &flat, &g.view([-1]));
    numerator / (denominator + 1e-8).unsqueeze(1) * ((-coverage).exp() * -1.0 + 1.0).unsqueeze(1)
}

/// Each point's splat scale: the mean distance to its 4 nearest other points.
pub fn spacing(points: &[Vec3], device: Device) -> Tensor {
    use rayon::prelude::*;
    let tree = rhpipe_geometry::kdtree::KdTree::new(points);
    let values: Vec<f32> = points
        .par_iter()
        .map_init(Vec::new, |out, p| {
            tree.k_nearest(*p, 5, out);
            let others: Vec<f32> = out.iter().skip(1).map(|(_, d2)| d2.sqrt()).collect();
            (others.iter().sum::<f32>() / others.len().max(1) as f32).max(1e-4)
        })
        .collect();
    Tensor::from_slice(&values).to_device(device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_lands_where_the_camera_sees_it_and_moves_its_image() {
        let camera = SplatCamera::orbit(0.0, 0.0, 32);
        let colours = Tensor::from_slice(&[1.0f32, 0.5]).view([1, 2]);
        let sigma = Tensor::from_slice(&[0.02f32]);
        let points = Tensor::from_slice(&[0.0f32, 0.0, 0.0]).view([1, 3]).set_requires_grad(true);
        let image = render(&points, &colours, &sigma, &camera);
        let values = Vec::<f32>::try_from(image.select(1, 0).contiguous()).unwrap();
        let (best, _) = values.iter().enumerate().fold((0, 0.0), |acc, (i, v)| if *v > acc.1 { (i, *v) } else { acc });
        // The origin projects to the image centre (pixel 16, 16 or its neighbours).
        let (row, col) = (best / 32, best % 32);
        assert!((15..=16).contains(&row) && (15..=16).contains(&col), "{row} {col}");
        // Gradients reach the position: pulling the image towards the right moves x.
        let weight = Tensor::arange(32, (Kind::Float, Device::Cpu)).repeat([32]).view([-1, 1]);
        (image.narrow(1, 0, 1) * weight).sum(Kind::Float).backward();
        let grad = Vec::<f32>::try_from(points.grad().view([-1])).unwrap();
        assert!(grad[0] > 0.0, "{grad:?}");
    }

    #[test]
    fn the_nearer_surface_wins() {
        let camera = SplatCamera::orbit(0.0, 0.0, 16);
        // Two points on the same ray, the nearer one (larger z: towards the camera) red.
        let points = Tensor::from_slice(&[0.0f32, 0.0, 0.2, 0.0, 0.0, -0.2]).view([2, 3]);
        let colours = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0]).view([2, 2]);
        let image = render(&points, &colours, &Tensor::from_slice(&[0.03f32, 0.03]), &camera);
        let centre = Vec::<f32>::try_from(image.select(0, 8 * 16 + 8).contiguous()).unwrap();
        assert!(centre[0] > 0.9 * (centre[0] + centre[1]), "{centre:?}");
    }
}
