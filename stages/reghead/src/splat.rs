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
//!
//! The renderer is fused: [`render`] is one pass over the points' footprints and
//! [`Splatted::backward`] its hand-written gradient, where libtorch's autograd of the same
//! function took ~25 small operations per view, each with its own buffers, and most of a
//! training step's splatting and a third of its backward pass (issue 34, BENCHMARKS.md).
//! The caller turns the image's gradient into the points' with [`Splatted::backward`]; the
//! tests hold both passes to libtorch's autograd of the same formulas.

use rhpipe_geometry::Vec3;

/// Footprint half-width in pixels (5x5).
const REACH: i32 = 2;
/// Soft z-buffer depth scale, canonical units (the head is 1 across).
const TAU: f32 = 0.01;
/// Depths are clamped to at least this before the projection (points behind the camera).
const NEAR: f32 = 1e-3;
/// The projected splat width, pixels, is clamped to this range.
const SIGMA_PX: (f32, f32) = (0.5, 3.0);
/// A point `MAX_BEHIND` tau behind a pixel's nearest weighs e^-50 there, and no less.
const MAX_BEHIND: f32 = 50.0;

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

/// One point seen by the camera: what its footprint and its gradient are computed from.
#[derive(Debug, Clone, Copy)]
struct Projected {
    /// Camera-space x, y and the clamped depth z.
    x: f32,
    y: f32,
    z: f32,
    /// Whether z is the point's own depth (not clamped to `NEAR`): else no gradient.
    z_free: bool,
    /// Image position, pixels.
    u: f32,
    v: f32,
    /// The footprint's top-left pixel (the projection's pixel minus `REACH`).
    left: i32,
    top: i32,
    /// Projected width, pixels, and whether it is unclamped (else no gradient through it).
    sigma_px: f32,
    sigma_free: bool,
    /// The world-space width.
    sigma: f32,
}

impl Projected {
    fn of(point: Vec3, sigma: f32, camera: &SplatCamera) -> Projected {
        let d = [point[0] - camera.centre[0], point[1] - camera.centre[1], point[2] - camera.centre[2]];
        let [x, y, depth] = camera.axes.map(|axis| d[0] * axis[0] + d[1] * axis[1] + d[2] * axis[2]);
        let z = depth.max(NEAR);
        let (f, half) = (camera.focal, camera.size as f32 / 2.0);
        let (u, v) = (x / z * f + half, half - y / z * f);
        let raw = sigma * f / z;
        Projected {
            x,
            y,
            z,
            z_free: depth >= NEAR,
            u,
            v,
            left: u.floor() as i32 - REACH,
            top: v.floor() as i32 - REACH,
            sigma_px: raw.clamp(SIGMA_PX.0, SIGMA_PX.1),
            sigma_free: (SIGMA_PX.0..=SIGMA_PX.1).contains(&raw),
            sigma,
        }
    }

    /// The footprint's pixels inside the image: (pixel index, dx, dy, weight g), where dx,
    /// dy are the pixel centre minus the projection.
    fn footprint(&self, size: usize) -> impl Iterator<Item = (usize, f32, f32, f32)> + '_ {
        let s = size as i32;
        let spread = self.sigma_px * self.sigma_px * 2.0;
        (0..=2 * REACH).flat_map(move |dy| (0..=2 * REACH).map(move |dx| (self.left + dx, self.top + dy))).filter_map(
            move |(px, py)| {
                if px < 0 || px >= s || py < 0 || py >= s {
                    return None;
                }
                let (ex, ey) = (px as f32 + 0.5 - self.u, py as f32 + 0.5 - self.v);
                let d2 = ex * ex + ey * ey;
                Some(((py * s + px) as usize, ex, ey, (-d2 / spread).exp()))
            },
        )
    }
}

/// One view's splatted image, and what its backward pass needs.
pub struct Splatted {
    /// (size², C), row-major from the top-left.
    pub image: Vec<f32>,
    channels: usize,
    size: usize,
    focal: f32,
    axes: [Vec3; 3],
    points: Vec<Projected>,
    /// Every point's footprint inside the image, point after point (`starts[i]..starts[i + 1]`
    /// are point i's): computed once, read by both passes.
    footprints: Vec<Footprint>,
    starts: Vec<usize>,
    /// Per pixel: the nearest depth among the points reaching it, sum g e^-behind c,
    /// sum g e^-behind, sum g.
    nearest: Vec<f32>,
    numerator: Vec<f32>,
    denominator: Vec<f32>,
    coverage: Vec<f32>,
}

/// One pixel of a point's footprint: the pixel, the pixel centre minus the projection (dx,
/// dy) and the weight g.
#[derive(Debug, Clone, Copy)]
struct Footprint {
    pixel: usize,
    dx: f32,
    dy: f32,
    g: f32,
}

/// How far behind a pixel's nearest surface a point at depth `z` is, in tau (clamped), and
/// whether that is unclamped (else no gradient through it).
fn behind(z: f32, nearest: f32) -> (f32, bool) {
    let raw = (z - nearest) / TAU;
    (raw.clamp(0.0, MAX_BEHIND), (0.0..=MAX_BEHIND).contains(&raw))
}

/// Renders `points` (P × 3, flat) with `colours` (P × C, flat) and world-space splat scales
/// `sigma` (P) into a (size², C) image.
pub fn render(points: &[f32], colours: &[f32], sigma: &[f32], camera: &SplatCamera) -> Splatted {
    let (size, count) = (camera.size, sigma.len());
    let channels = colours.len().checked_div(count).unwrap_or(0);
    let pixels = size * size;
    let points: Vec<Projected> =
        points.chunks_exact(3).zip(sigma).map(|(p, &s)| Projected::of([p[0], p[1], p[2]], s, camera)).collect();
    let mut starts = Vec::with_capacity(points.len() + 1);
    let mut footprints = Vec::with_capacity(points.len() * (2 * REACH as usize + 1).pow(2));
    // The per-pixel nearest depth first (a constant of the step), then the weighted sums.
    let mut nearest = vec![1e9f32; pixels];
    for point in &points {
        starts.push(footprints.len());
        for (pixel, dx, dy, g) in point.footprint(size) {
            nearest[pixel] = nearest[pixel].min(point.z);
            footprints.push(Footprint { pixel, dx, dy, g });
        }
    }
    starts.push(footprints.len());
    let (mut numerator, mut denominator, mut coverage) =
        (vec![0.0f32; pixels * channels], vec![0.0f32; pixels], vec![0.0f32; pixels]);
    for (i, (point, colour)) in points.iter().zip(colours.chunks_exact(channels.max(1))).enumerate() {
        for &Footprint { pixel, g, .. } in &footprints[starts[i]..starts[i + 1]] {
            let w = g * (-behind(point.z, nearest[pixel]).0).exp();
            for (sum, c) in numerator[pixel * channels..(pixel + 1) * channels].iter_mut().zip(colour) {
                *sum += w * c;
            }
            denominator[pixel] += w;
            coverage[pixel] += g;
        }
    }
    let mut image = vec![0.0f32; pixels * channels];
    for pixel in 0..pixels {
        let opacity = 1.0 - (-coverage[pixel]).exp();
        for c in pixel * channels..(pixel + 1) * channels {
            image[c] = numerator[c] / (denominator[pixel] + 1e-8) * opacity;
        }
    }
    Splatted {
        image,
        channels,
        size,
        focal: camera.focal,
        axes: camera.axes,
        points,
        footprints,
        starts,
        nearest,
        numerator,
        denominator,
        coverage,
    }
}

impl Splatted {
    /// d loss / d points (P × 3, flat), from d loss / d image (size², C); `colours` are the
    /// ones rendered. The splat widths and colours are constants of the loss (the neutral's).
    pub fn backward(&self, colours: &[f32], grad_image: &[f32]) -> Vec<f32> {
        let (pixels, channels) = (self.size * self.size, self.channels);
        // Per pixel, the gradient of the numerator's channels, of the denominator and of
        // the coverage: image = numerator / (denominator + 1e-8) * (1 - e^-coverage).
        let mut grad_numerator = vec![0.0f32; pixels * channels];
        let (mut grad_denominator, mut grad_coverage) = (vec![0.0f32; pixels], vec![0.0f32; pixels]);
        for pixel in 0..pixels {
            let denominator = self.denominator[pixel] + 1e-8;
            let transparency = (-self.coverage[pixel]).exp();
            let opacity = 1.0 - transparency;
            for c in pixel * channels..(pixel + 1) * channels {
                let mean = self.numerator[c] / denominator;
                grad_numerator[c] = grad_image[c] / denominator * opacity;
                grad_denominator[pixel] -= grad_image[c] * mean / denominator * opacity;
                grad_coverage[pixel] += grad_image[c] * mean * transparency;
            }
        }
        let mut out = vec![0.0f32; 3 * self.points.len()];
        let chunks = self.points.iter().zip(colours.chunks_exact(channels.max(1))).zip(out.chunks_exact_mut(3));
        for (i, ((point, colour), grad)) in chunks.enumerate() {
            let (mut grad_u, mut grad_v, mut grad_z, mut grad_sigma_px) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
            let spread = point.sigma_px * point.sigma_px * 2.0;
            for &Footprint { pixel, dx: ex, dy: ey, g } in &self.footprints[self.starts[i]..self.starts[i + 1]] {
                let (behind, behind_free) = behind(point.z, self.nearest[pixel]);
                let attenuation = (-behind).exp();
                let numerator = &grad_numerator[pixel * channels..(pixel + 1) * channels];
                let grad_w = numerator.iter().zip(colour).map(|(n, c)| n * c).sum::<f32>() + grad_denominator[pixel];
                // w = g e^-behind, behind = (z - nearest) / tau.
                let grad_g = grad_w * attenuation + grad_coverage[pixel];
                if behind_free {
                    grad_z -= grad_w * g * attenuation / TAU;
                }
                // g = exp(-d2 / 2 sigma_px^2), d2 = ex^2 + ey^2, ex = pixel x + 0.5 - u.
                let grad_d2 = -grad_g * g / spread;
                grad_u -= 2.0 * grad_d2 * ex;
                grad_v -= 2.0 * grad_d2 * ey;
                grad_sigma_px += grad_g * g * (ex * ex + ey * ey) / (point.sigma_px * point.sigma_px * point.sigma_px);
            }
            // u = x / z f + size / 2, v = size / 2 - y / z f, sigma_px = sigma f / z.
            let (f, z) = (self.focal, point.z);
            if point.sigma_free {
                grad_z -= grad_sigma_px * point.sigma * f / (z * z);
            }
            grad_z += (point.y * grad_v - point.x * grad_u) * f / (z * z);
            let local = [grad_u * f / z, -grad_v * f / z, if point.z_free { grad_z } else { 0.0 }];
            for (k, g) in grad.iter_mut().enumerate() {
                *g = local[0] * self.axes[0][k] + local[1] * self.axes[1][k] + local[2] * self.axes[2][k];
            }
        }
        out
    }
}

/// Each point's splat scale: the mean distance to its 4 nearest other points (`tree`: a k-d
/// tree over `points`, which the caller may search for other terms too).
pub fn spacing(points: &[Vec3], tree: &rhpipe_geometry::kdtree::KdTree) -> Vec<f32> {
    use rayon::prelude::*;
    points
        .par_iter()
        .map_init(Vec::new, |out, p| {
            tree.k_nearest(*p, 5, out);
            let others: Vec<f32> = out.iter().skip(1).map(|(_, d2)| d2.sqrt()).collect();
            (others.iter().sum::<f32>() / others.len().max(1) as f32).max(1e-4)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::to_vec;
    use rhpipe_geometry::rng::Rng;
    use tch::{Device, Kind, Tensor};

    /// The renderer's formulas as libtorch operations, differentiated by autograd: what the
    /// fused passes must equal (the training loss before they existed).
    fn autograd_render(points: &Tensor, colours: &Tensor, sigma: &Tensor, camera: &SplatCamera) -> Tensor {
        let s = camera.size as i64;
        let axes = Tensor::from_slice(&camera.axes.iter().flatten().copied().collect::<Vec<f32>>()).view([3, 3]);
        let local = (points - Tensor::from_slice(&camera.centre)).matmul(&axes.tr());
        let (x, y, z) = (local.select(1, 0), local.select(1, 1), local.select(1, 2).clamp_min(f64::from(NEAR)));
        let f = f64::from(camera.focal);
        let u = &x / &z * f + (s as f64) / 2.0;
        let v = (s as f64) / 2.0 - &y / &z * f;
        let sigma_px = (sigma * f / &z).clamp(f64::from(SIGMA_PX.0), f64::from(SIGMA_PX.1));
        let steps = Tensor::arange_start(i64::from(-REACH), i64::from(REACH) + 1, (Kind::Float, Device::Cpu));
        let width = i64::from(2 * REACH + 1);
        let du = steps.view([1, 1, -1]).expand([1, width, width], false).reshape([1, -1]);
        let dv = steps.view([1, -1, 1]).expand([1, width, width], false).reshape([1, -1]);
        let px = u.detach().floor().unsqueeze(1) + du;
        let py = v.detach().floor().unsqueeze(1) + dv;
        let inside = px.ge(0.0).logical_and(&px.lt(s as f64)).logical_and(&py.ge(0.0)).logical_and(&py.lt(s as f64));
        let d2 = (&px + 0.5 - u.unsqueeze(1)).square() + (&py + 0.5 - v.unsqueeze(1)).square();
        let g = (-d2 / (sigma_px.square().unsqueeze(1) * 2.0)).exp() * inside.to_kind(Kind::Float);
        let pixel = (py.clamp(0.0, (s - 1) as f64) * s as f64 + px.clamp(0.0, (s - 1) as f64)).to_kind(Kind::Int64);
        let depth = z.detach().unsqueeze(1).expand_as(&g).contiguous();
        let nearest = Tensor::full([s * s], 1e9, (Kind::Float, Device::Cpu)).index_reduce(
            0,
            &pixel.masked_select(&inside),
            &depth.masked_select(&inside),
            "amin",
            true,
        );
        let behind = ((z.unsqueeze(1) - nearest.index_select(0, &pixel.view([-1])).view_as(&g)) / f64::from(TAU))
            .clamp(0.0, f64::from(MAX_BEHIND));
        let w = &g * (-behind).exp();
        let flat = pixel.view([-1]);
        let c = colours.size()[1];
        let sums = |values: &Tensor, columns: i64| {
            Tensor::zeros([s * s, columns], (Kind::Float, Device::Cpu)).index_add(0, &flat, &values.view([-1, columns]))
        };
        let numerator = sums(&(w.unsqueeze(-1) * colours.unsqueeze(1)), c);
        let (denominator, coverage) = (sums(&w, 1), sums(&g, 1));
        numerator / (denominator + 1e-8) * ((-coverage).exp() * -1.0 + 1.0)
    }

    #[test]
    fn the_fused_passes_are_autograds_of_the_same_formulas() {
        let mut rng = Rng::new(11, 3);
        let n = 400;
        // A head-sized cloud, some of it past the image's edges, widths from below the
        // clamp's floor to above its ceiling, and a few points behind the camera plane.
        let mut points: Vec<f32> = (0..3 * n).map(|_| rng.range(-0.7, 0.7)).collect();
        for p in points.chunks_exact_mut(3).take(5) {
            p[2] = 2.5;
        }
        let sigma: Vec<f32> = (0..n).map(|_| rng.range(0.002, 0.12)).collect();
        let colours: Vec<f32> = (0..5 * n).map(|_| rng.range(0.0, 1.0)).collect();
        for camera in [SplatCamera::orbit(25.0, -10.0, 32), SplatCamera::orbit(-50.0, 20.0, 24)] {
            let fused = render(&points, &colours, &sigma, &camera);
            let leaf = Tensor::from_slice(&points).view([-1, 3]).set_requires_grad(true);
            let reference = autograd_render(
                &leaf,
                &Tensor::from_slice(&colours).view([-1, 5]),
                &Tensor::from_slice(&sigma),
                &camera,
            );
            let image_gap = fused.image.iter().zip(to_vec(&reference)).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(image_gap < 1e-6, "{image_gap}");
            let upstream: Vec<f32> = (0..fused.image.len()).map(|_| rng.range(-1.0, 1.0)).collect();
            (&reference * Tensor::from_slice(&upstream).view_as(&reference)).sum(Kind::Float).backward();
            let want = to_vec(&leaf.grad());
            let got = fused.backward(&colours, &upstream);
            let scale = want.iter().map(|g| g.abs()).fold(0.0, f32::max);
            let gap = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(scale > 1.0 && gap <= 1e-5 * scale, "gap {gap} of {scale}");
        }
    }

    #[test]
    fn a_point_lands_where_the_camera_sees_it_and_moves_its_image() {
        let camera = SplatCamera::orbit(0.0, 0.0, 32);
        let rendered = render(&[0.0, 0.0, 0.0], &[1.0, 0.5], &[0.02], &camera);
        let values: Vec<f32> = rendered.image.chunks_exact(2).map(|c| c[0]).collect();
        let (best, _) = values.iter().enumerate().fold((0, 0.0), |acc, (i, v)| if *v > acc.1 { (i, *v) } else { acc });
        // The origin projects to the image centre (pixel 16, 16 or its neighbours).
        let (row, col) = (best / 32, best % 32);
        assert!((15..=16).contains(&row) && (15..=16).contains(&col), "{row} {col}");
        // Gradients reach the position: pulling the image towards the right moves x.
        let upstream: Vec<f32> = (0..32 * 32).flat_map(|i| [(i % 32) as f32, 0.0]).collect();
        assert!(rendered.backward(&[1.0, 0.5], &upstream)[0] > 0.0);
    }

    #[test]
    fn the_nearer_surface_wins() {
        let camera = SplatCamera::orbit(0.0, 0.0, 16);
        // Two points on the same ray, the nearer one (larger z: towards the camera) red.
        let rendered = render(&[0.0, 0.0, 0.2, 0.0, 0.0, -0.2], &[1.0, 0.0, 0.0, 1.0], &[0.03, 0.03], &camera);
        let centre = &rendered.image[2 * (8 * 16 + 8)..2 * (8 * 16 + 9)];
        assert!(centre[0] > 0.9 * (centre[0] + centre[1]), "{centre:?}");
    }
}
