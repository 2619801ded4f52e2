//! Which pixels' primary rays can hit a scene at all: the image rectangle that its bounding
//! box projects into. The renderer writes the other pixels as misses without tracing them.
//!
//! Why it pays: in an evaluation view the head covers a fraction of the image; a packet of
//! rays that all miss still costs an Embree call, its setup and its result reads.
//!
//! Why it is exact: a ray can hit only a point of the box, and with every corner of the box
//! in front of the camera its projection is the convex hull of the corners' projections, so
//! a pixel whose centre projects outside the corners' bounding rectangle (widened by a pixel
//! for rounding, far more than the f32 ray directions' error) cannot hit. Where a corner is
//! at or behind the camera's plane, or the camera's rotation is not a rotation, every pixel
//! is traced.

use rhpipe_geometry::{Camera, Vec3};
use std::ops::Range;

/// A rectangle of pixels: columns `x`, rows `y` (either empty: no pixel).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct PixelRect {
    pub x: Range<usize>,
    pub y: Range<usize>,
}

impl PixelRect {
    /// Whether the rectangle meets the block of columns `x` and rows `y`.
    pub fn meets(&self, x: Range<usize>, y: Range<usize>) -> bool {
        x.start < self.x.end && self.x.start < x.end && y.start < self.y.end && self.y.start < y.end
    }
}

/// The pixels of `camera` whose rays can hit something inside the box `bounds` (min, max
/// corners); `None` bounds (an empty scene): no pixel.
pub(crate) fn reachable_pixels(camera: &Camera, bounds: Option<[Vec3; 2]>) -> PixelRect {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let everything = PixelRect { x: 0..w, y: 0..h };
    let Some([lo, hi]) = bounds else {
        return PixelRect { x: 0..0, y: 0..0 };
    };
    if !is_rotation(&camera.rotation) {
        return everything;
    }
    let (mut u, mut v) = ((f64::INFINITY, f64::NEG_INFINITY), (f64::INFINITY, f64::NEG_INFINITY));
    for corner in 0..8 {
        let [x, y, z] =
            camera.to_camera_wide(std::array::from_fn(|k| if corner >> k & 1 == 0 { lo[k] } else { hi[k] }));
        if z <= 1e-6 {
            return everything;
        }
        // Pixel i's centre is at ratio (i + 0.5 - principal) / focal (Camera::ray_direction).
        let (px, py) = (
            x / z * f64::from(camera.fx) + f64::from(camera.cx) - 0.5,
            y / z * f64::from(camera.fy) + f64::from(camera.cy) - 0.5,
        );
        u = (u.0.min(px), u.1.max(px));
        v = (v.0.min(py), v.1.max(py));
    }
    if ![u.0, u.1, v.0, v.1].iter().all(|c| c.is_finite()) {
        return everything;
    }
    let span = |(lo, hi): (f64, f64), size: usize| -> Range<usize> {
        let first = (lo.floor() - 1.0).clamp(0.0, size as f64);
        let end = (hi.ceil() + 2.0).clamp(0.0, size as f64);
        first as usize..(end as usize).max(first as usize)
    };
    PixelRect { x: span(u, w), y: span(v, h) }
}

/// Whether the rows are orthonormal to within f32 rounding (the rectangle's margin assumes
/// that camera coordinates are the rays' own).
fn is_rotation(rows: &[Vec3; 3]) -> bool {
    (0..3).all(|i| {
        (0..3).all(|j| {
            let dot: f64 = (0..3).map(|k| f64::from(rows[i][k]) * f64::from(rows[j][k])).sum();
            (dot - if i == j { 1.0 } else { 0.0 }).abs() < 1e-4
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{camera_rays, cast_rays_packets, render, Device, INVALID_ID};
    use rhpipe_geometry::shapes::icosphere;

    #[test]
    fn a_render_is_the_trace_of_every_pixel_and_traces_fewer() {
        let device = Device::new("verbose=0").expect("Embree device");
        let mesh = icosphere([0.3, -0.1, 0.05], 0.45, 4);
        let scene = device.scene(&mesh).expect("scene");
        // Sizes in whole 4 x 4 blocks, so the full trace's packets are the render's. The
        // sphere off-centre: from afar, partly out of the image, from close by, and from
        // inside its box (every pixel traced).
        let inside = Camera::look_at([0.3, -0.1, 0.05], [0.3, -0.1, 1.0], [0.0, 1.0, 0.0], 90.0, 32, 32);
        let cameras = [
            Camera::orbit(0.0, 0.0, 4.0, 30.0, 64, 48),
            Camera::orbit(70.0, -20.0, 1.2, 40.0, 64, 64),
            Camera::orbit(-30.0, 10.0, 0.9, 60.0, 32, 32),
            inside,
        ];
        for camera in &cameras {
            let reach = reachable_pixels(camera, scene.bounds());
            let frame = render(&scene, &mesh, camera);
            let (rays, pixel_of) = camera_rays(camera);
            let mut hit = vec![false; frame.hit.len()];
            for (ray_hit, &pixel) in cast_rays_packets(&scene, &rays, true).iter().zip(&pixel_of) {
                if ray_hit.primitive == INVALID_ID {
                    continue;
                }
                hit[pixel] = true;
                let (x, y) = (pixel % camera.width as usize, pixel / camera.width as usize);
                assert!(reach.meets(x..x + 1, y..y + 1), "pixel ({x}, {y}) hits outside {reach:?}");
                assert_eq!(
                    (frame.triangle[pixel], frame.depth[pixel].to_bits()),
                    (ray_hit.primitive, ray_hit.t_hit.to_bits())
                );
            }
            assert_eq!(frame.hit, hit);
            assert!(hit.iter().any(|h| *h));
        }
        let far = reachable_pixels(&cameras[0], scene.bounds());
        assert!(far.x.len() * far.y.len() < 64 * 48 / 3, "the distant view traces about the sphere's box: {far:?}");
        assert_eq!(reachable_pixels(&cameras[3], scene.bounds()), PixelRect { x: 0..32, y: 0..32 });
        assert_eq!(reachable_pixels(&cameras[0], None), PixelRect { x: 0..0, y: 0..0 });
    }
}
