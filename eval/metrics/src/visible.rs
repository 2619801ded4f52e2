//! The visible Chamfer distance of two renders of one view: [`crate::chamfer`] of their
//! hit pixels' surface points, found through the image instead of a 3-D structure.
//!
//! Why it can: both renders come from the same camera, and a render's point at pixel j lies
//! on pixel j's ray. So the points of one render within a distance r of a point q of the
//! other are among the pixels whose rays meet the ball of radius r around q — a small
//! window around q's own pixel, computed from the camera (`window`). The other render's
//! points at and around q's pixel (3 × 3) give r: one of them is at that distance. The
//! nearest point is then the least distance over the window's hit pixels — the same set
//! minimum, of the same f64 distances, as the grid search of [`crate::grid`], which is
//! still used where the window would be large (a depth edge, no hit around the pixel).

use crate::grid::{floor, nearer, squared_distance, PointGrid};
use rhpipe_geometry::camera::Camera;
use rhpipe_geometry::Vec3;
use std::sync::OnceLock;

/// A window of more pixels than this is searched through the point grid instead (built
/// once per render, and only if some point needs it).
const MAX_WINDOW_PIXELS: usize = 121;

/// One render's buffers that the distance reads: per pixel, the surface point and the hit.
#[derive(Clone, Copy)]
pub struct Points<'a> {
    pub position: &'a [Vec3],
    pub hit: &'a [bool],
}

/// The visible Chamfer distance between two renders of `camera`'s view (row-major
/// `position` / `hit` buffers of its size); `squared`: of squared distances. Equal to
/// [`crate::chamfer`] of the two sets of hit points; `None` if either render has none.
pub fn visible_chamfer(pred: Points, target: Points, camera: &Camera, squared: bool) -> Option<f64> {
    let (p, g) = (hit_pixels(pred), hit_pixels(target));
    if p.is_empty() || g.is_empty() {
        return None;
    }
    Some(mean_nearest(&p, pred, target, camera, squared) + mean_nearest(&g, target, pred, camera, squared))
}

/// The hit pixels of a render, in pixel order.
fn hit_pixels(render: Points) -> Vec<usize> {
    render.hit.iter().enumerate().filter(|(_, h)| **h).map(|(i, _)| i).collect()
}

/// The mean over `from`'s hit pixels of the (squared) distance to `to`'s nearest point.
fn mean_nearest(pixels: &[usize], from: Points, to: Points, camera: &Camera, squared: bool) -> f64 {
    use rayon::prelude::*;
    let grid = OnceLock::new();
    let grid = || grid.get_or_init(|| PointGrid::new(&pixels_points(to)));
    let distances: Vec<f64> = pixels
        .par_iter()
        .map(|&pixel| {
            let q = from.position[pixel];
            let d2 = match search_window(camera, to, pixel, q) {
                Some(Search::Window(bound, window)) => window.nearest(to, camera.width as usize, q, bound),
                Some(Search::Grid(bound)) => grid().nearest_squared_within(q, bound).unwrap_or(0.0),
                None => grid().nearest_squared(q).unwrap_or(0.0),
            };
            if squared { d2 } else { d2.sqrt() }
        })
        .collect();
    distances.iter().sum::<f64>() / pixels.len() as f64
}

fn pixels_points(render: Points) -> Vec<Vec3> {
    render.position.iter().zip(render.hit).filter(|(_, h)| **h).map(|(p, _)| *p).collect()
}

/// How to find the nearest point of a render to `q` (the other render's point at `pixel`).
enum Search {
    /// The squared distance to one point, and a window holding every nearer one.
    Window(f64, Window),
    /// The squared distance to one point, the window too large.
    Grid(f64),
}

/// `None` when the render has no hit around `pixel` (no bound: the grid searches all).
fn search_window(camera: &Camera, render: Points, pixel: usize, q: Vec3) -> Option<Search> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let (x, y) = (pixel % w, pixel / w);
    let around = Window { x: x.saturating_sub(1)..(x + 2).min(w), y: y.saturating_sub(1)..(y + 2).min(h) };
    let bound = around.nearest(render, w, q, f64::INFINITY);
    if !bound.is_finite() {
        return None;
    }
    Some(match Window::of_ball(camera, q, bound.sqrt()) {
        Some(window) if window.x.len() * window.y.len() <= MAX_WINDOW_PIXELS => Search::Window(bound, window),
        _ => Search::Grid(bound),
    })
}

/// A rectangle of pixels (columns `x`, rows `y`).
struct Window {
    x: std::ops::Range<usize>,
    y: std::ops::Range<usize>,
}

impl Window {
    /// The pixels whose rays can meet the ball of `radius` around `q`, with a pixel's margin
    /// for rounding; `None` if the ball reaches the camera's plane. In camera coordinates a
    /// point on pixel (x, y)'s ray has X / Z = (x + 0.5 - cx) / fx (and Y / Z likewise); over
    /// the ball, inside the box of half-side `radius`, X / Z lies between the ratios of the
    /// box's corners.
    fn of_ball(camera: &Camera, q: Vec3, radius: f64) -> Option<Window> {
        let radius = radius * (1.0 + 1e-6) + 1e-9;
        let [cx, cy, cz] = camera.to_camera_wide(q);
        if cz - radius <= 1e-6 {
            return None;
        }
        let span = |c: f64, focal: f32, principal: f32, size: u32| -> std::ops::Range<usize> {
            let ratios = [(c - radius) / (cz - radius), (c - radius) / (cz + radius), (c + radius) / (cz - radius), (c + radius) / (cz + radius)];
            let (lo, hi) = ratios.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| (lo.min(*r), hi.max(*r)));
            // Pixel i's centre is at ratio (i + 0.5 - principal) / focal.
            let to_pixel = |ratio: f64| ratio * f64::from(focal) + f64::from(principal) - 0.5;
            let first = (-floor(-to_pixel(lo)) - 1.0).clamp(0.0, f64::from(size));
            let last = (floor(to_pixel(hi)) + 1.0).clamp(-1.0, f64::from(size) - 1.0);
            first as usize..(last + 1.0).max(first) as usize
        };
        Some(Window { x: span(cx, camera.fx, camera.cx, camera.width), y: span(cy, camera.fy, camera.cy, camera.height) })
    }

    /// The least squared distance from `q` to the render's hit points in the window, or
    /// `bound` if none is nearer.
    fn nearest(&self, render: Points, width: usize, q: Vec3, bound: f64) -> f64 {
        let mut best = bound;
        for y in self.y.clone() {
            for n in y * width + self.x.start..y * width + self.x.end {
                if render.hit[n] {
                    best = nearer(best, squared_distance(render.position[n], q));
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A render of a height field by `camera`: pixel j's point on its ray at depth
    /// `depth(u, v)` (u, v in [0, 1) across the image), holes where `hole` says.
    fn render(camera: &Camera, depth: impl Fn(f32, f32) -> f32, hole: impl Fn(usize) -> bool) -> (Vec<Vec3>, Vec<bool>) {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let position = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let d = camera.ray_direction(x as u32, y as u32);
                let t = depth(x as f32 / w as f32, y as f32 / h as f32);
                std::array::from_fn(|k| camera.position[k] + t * d[k])
            })
            .collect();
        (position, (0..w * h).map(|i| !hole(i)).collect())
    }

    fn points(r: &(Vec<Vec3>, Vec<bool>)) -> Points<'_> {
        Points { position: &r.0, hit: &r.1 }
    }

    #[test]
    fn the_windowed_chamfer_is_the_chamfer_of_the_hit_points() {
        let camera = Camera::orbit(20.0, -10.0, 2.5, 30.0, 80, 64);
        // Smooth bumps, a depth step (a large window: the grid), sparse holes and a band
        // one render misses entirely (no hit around: the unbounded search).
        let pred = render(&camera, |u, v| 2.3 + 0.05 * (9.0 * u).sin() * (6.0 * v).cos() + if u > 0.6 { 0.3 } else { 0.0 }, |i| (i * 7 + 1) % 13 == 0);
        let target = render(&camera, |u, v| 2.32 + 0.04 * (8.0 * u + 0.5).sin() * (7.0 * v).cos(), |i| (i * 5 + 3) % 11 == 0 || i % 80 < 6);
        for squared in [false, true] {
            let of_sets = crate::chamfer(&pixels_points(points(&pred)), &pixels_points(points(&target)), squared);
            assert!(of_sets.is_some());
            assert_eq!(visible_chamfer(points(&pred), points(&target), &camera, squared), of_sets);
        }
        let none = vec![false; pred.1.len()];
        assert_eq!(visible_chamfer(Points { position: &pred.0, hit: &none }, points(&target), &camera, false), None);
    }

    #[test]
    fn a_window_holds_every_pixel_whose_ray_meets_the_ball() {
        let camera = Camera::orbit(-35.0, 15.0, 2.5, 30.0, 96, 96);
        let q = {
            let d = camera.ray_direction(40, 57);
            std::array::from_fn(|k| camera.position[k] + 2.4 * d[k])
        };
        let radius = 0.03f64;
        let window = Window::of_ball(&camera, q, radius).expect("in front of the camera");
        for y in 0..96u32 {
            for x in 0..96u32 {
                // The ray's closest approach to q.
                let d = camera.ray_direction(x, y);
                let rel: [f64; 3] = std::array::from_fn(|k| f64::from(q[k]) - f64::from(camera.position[k]));
                let dd: f64 = d.iter().map(|c| f64::from(*c).powi(2)).sum();
                let t = (0..3).map(|k| rel[k] * f64::from(d[k])).sum::<f64>() / dd;
                let miss: f64 = (0..3).map(|k| (rel[k] - t * f64::from(d[k])).powi(2)).sum::<f64>().sqrt();
                if miss <= radius {
                    assert!(window.x.contains(&(x as usize)) && window.y.contains(&(y as usize)), "pixel ({x}, {y}) meets the ball, outside {:?} x {:?}", window.x, window.y);
                }
            }
        }
        assert!(window.x.len() * window.y.len() < 96 * 96 / 4, "the window is a small part of the image");
    }
}
