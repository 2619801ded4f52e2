//! The visible Chamfer distance of two renders of one view: [`crate::chamfer`] of their
//! hit pixels' surface points, found through the image instead of a 3-D structure.
//!
//! Why it can: both renders come from the same camera, and a render's point at pixel j lies
//! on pixel j's ray. So the points of one render within a distance r of a point q of the
//! other are among the pixels whose rays meet the ball of radius r around q — a small
//! window around q's own pixel, computed from the camera (`ball_reach`). The other render's
//! points at and around q's pixel (3 × 3) give r: one of them is at that distance. For most
//! points the window is that 3 × 3 itself, and its nearest is the answer; otherwise the
//! nearest point is the least distance over the window's hit pixels — the same set minimum,
//! of the same f64 distances, as the grid search of [`crate::grid`], which is still used
//! where the window would be large (a depth edge, no hit around the pixel).

use crate::grid::{nearer, squared_distance, PointGrid};
use rhpipe_geometry::camera::Camera;
use rhpipe_geometry::Vec3;

/// A window of more pixels than this is searched through the point grid instead (built
/// once per render).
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
    // The point grids for the points a window cannot answer, both built at once on two
    // threads before the searches: built lazily, the first far point's thread built one while
    // the others waited on it (and all but a few pairs of real renders have far points).
    let (pred_grid, target_grid) =
        rayon::join(|| PointGrid::new(&points_at(pred, &p)), || PointGrid::new(&points_at(target, &g)));
    Some(
        mean_nearest(&p, pred, target, &target_grid, camera, squared)
            + mean_nearest(&g, target, pred, &pred_grid, camera, squared),
    )
}

/// The hit pixels of a render, in pixel order.
fn hit_pixels(render: Points) -> Vec<usize> {
    render.hit.iter().enumerate().filter(|(_, h)| **h).map(|(i, _)| i).collect()
}

/// The mean over `from`'s hit pixels of the (squared) distance to `to`'s nearest point.
fn mean_nearest(pixels: &[usize], from: Points, to: Points, grid: &PointGrid, camera: &Camera, squared: bool) -> f64 {
    use rayon::prelude::*;
    let distances: Vec<f64> = pixels
        .par_iter()
        .map(|&pixel| {
            let q = from.position[pixel];
            let d2 = match search_window(camera, to, pixel, q) {
                Some(Search::Found(d2)) => d2,
                Some(Search::Window(bound, window)) => window.nearest(to, camera.width as usize, q, bound),
                Some(Search::Grid(bound)) => grid.nearest_squared_within(q, bound).unwrap_or(0.0),
                None => grid.nearest_squared(q).unwrap_or(0.0),
            };
            if squared {
                d2
            } else {
                d2.sqrt()
            }
        })
        .collect();
    distances.iter().sum::<f64>() / pixels.len() as f64
}

/// The render's points at `pixels`.
fn points_at(render: Points, pixels: &[usize]) -> Vec<Vec3> {
    pixels.iter().map(|&i| render.position[i]).collect()
}

/// How to find the nearest point of a render to `q` (the other render's point at `pixel`).
enum Search {
    /// The squared distance to the nearest point.
    Found(f64),
    /// The squared distance to one point, and a window holding every nearer one.
    Window(f64, Window),
    /// The squared distance to one point, the window too large.
    Grid(f64),
}

/// `None` when the render has no hit around `pixel` (no bound: the grid searches all).
fn search_window(camera: &Camera, render: Points, pixel: usize, q: Vec3) -> Option<Search> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let (x, y) = (pixel % w, pixel / w);
    let around = Window::around(x, y, [1, 1], w, h);
    let bound = around.nearest(render, w, q, f64::INFINITY);
    if !bound.is_finite() {
        return None;
    }
    let Some([rx, ry]) = ball_reach(camera, camera.to_camera_wide(q), bound.sqrt(), x, y) else {
        return Some(Search::Grid(bound));
    };
    // |i - x| <= rx for every pixel i of the ball: within floor(rx) (truncation, the reaches
    // being positive; saturating for a ball that reaches the camera's plane almost).
    let (kx, ky) = (rx as usize, ry as usize);
    Some(if kx <= 1 && ky <= 1 {
        // The ball's pixels are among the 3 x 3 just searched (most points'): its nearest is the nearest.
        Search::Found(bound)
    } else if kx.saturating_mul(2).saturating_add(1).saturating_mul(ky.saturating_mul(2).saturating_add(1))
        <= MAX_WINDOW_PIXELS
    {
        Search::Window(bound, Window::around(x, y, [kx, ky], w, h))
    } else {
        Search::Grid(bound)
    })
}

/// How far, in pixels, the pixels whose rays meet the ball of `radius` around `centre`
/// (camera coordinates) can lie from pixel (x, y): every such pixel (i, j) has |i - x| <=
/// the first and |j - y| <= the second; `None` if the ball reaches the camera's plane.
///
/// A point on pixel i's ray has X / Z = (i + 0.5 - principal) / focal, i.e. pixel coordinate
/// u = focal · X / Z + principal - 0.5 = i. Over the ball (inside the box of half-side r)
/// X / Z differs from the centre's X_c / Z_c by at most r (Z_c + |X_c|) / (Z_c (Z_c - r)), so
/// |i - x| <= |u_c - x| + focal · that, u_c being the centre's coordinate (for a query at
/// pixel x, about x). The radius is widened by a hair for the rounding of the square root it
/// comes from and of the camera transform, and the reach by a hundredth of a pixel for that
/// of the renders' points, which lie on their pixels' rays only up to f32 rounding (~10⁻⁴
/// px at 512²): one division where the corners' ratios took eight.
fn ball_reach(camera: &Camera, [cx, cy, cz]: [f64; 3], radius: f64, x: usize, y: usize) -> Option<[f64; 2]> {
    let radius = radius * (1.0 + 1e-6) + 1e-9;
    let near = cz - radius;
    if near <= 1e-6 {
        return None;
    }
    let scale = 1.0 / (cz * near);
    let axis = |c: f64, focal: f32, principal: f32, at: usize| {
        let focal = f64::from(focal);
        // (u_c - x) Z_c = focal X_c + (principal - 0.5 - x) Z_c.
        let offset = (c * focal + (f64::from(principal) - 0.5 - at as f64) * cz).abs();
        (offset * near + focal * radius * (cz + c.abs())) * scale + 0.01
    };
    Some([axis(cx, camera.fx, camera.cx, x), axis(cy, camera.fy, camera.cy, y)])
}

/// A rectangle of pixels (columns `x`, rows `y`).
struct Window {
    x: std::ops::Range<usize>,
    y: std::ops::Range<usize>,
}

impl Window {
    /// The pixels within kx columns and ky rows of (x, y), clipped to a `w` × `h` image.
    fn around(x: usize, y: usize, [kx, ky]: [usize; 2], w: usize, h: usize) -> Window {
        Window { x: x.saturating_sub(kx)..(x + kx + 1).min(w), y: y.saturating_sub(ky)..(y + ky + 1).min(h) }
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
    fn render(
        camera: &Camera,
        depth: impl Fn(f32, f32) -> f32,
        hole: impl Fn(usize) -> bool,
    ) -> (Vec<Vec3>, Vec<bool>) {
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
        let pred = render(
            &camera,
            |u, v| 2.3 + 0.05 * (9.0 * u).sin() * (6.0 * v).cos() + if u > 0.6 { 0.3 } else { 0.0 },
            |i| (i * 7 + 1) % 13 == 0,
        );
        let target = render(
            &camera,
            |u, v| 2.32 + 0.04 * (8.0 * u + 0.5).sin() * (7.0 * v).cos(),
            |i| (i * 5 + 3) % 11 == 0 || i % 80 < 6,
        );
        for squared in [false, true] {
            let of_sets = crate::chamfer(
                &points_at(points(&pred), &hit_pixels(points(&pred))),
                &points_at(points(&target), &hit_pixels(points(&target))),
                squared,
            );
            assert!(of_sets.is_some());
            assert_eq!(visible_chamfer(points(&pred), points(&target), &camera, squared), of_sets);
        }
        let none = vec![false; pred.1.len()];
        assert_eq!(visible_chamfer(Points { position: &pred.0, hit: &none }, points(&target), &camera, false), None);
    }

    #[test]
    fn the_reach_holds_every_pixel_whose_ray_meets_the_ball() {
        let camera = Camera::orbit(-35.0, 15.0, 2.5, 30.0, 96, 96);
        // Queries at pixel centres (as a render's points are) near the middle and the edges,
        // balls from a fraction of a pixel's footprint (~0.01 here) to several.
        for (px, py) in [(40u32, 57u32), (2, 3), (93, 48), (70, 90)] {
            let q: Vec3 = {
                let d = camera.ray_direction(px, py);
                std::array::from_fn(|k| camera.position[k] + 2.4 * d[k])
            };
            for radius in [0.002f64, 0.008, 0.015, 0.03, 0.06] {
                let [rx, ry] = ball_reach(&camera, camera.to_camera_wide(q), radius, px as usize, py as usize)
                    .expect("in front of the camera");
                let mut farthest = [0.0f64; 2];
                for y in 0..96u32 {
                    for x in 0..96u32 {
                        // The ray's closest approach to q.
                        let d = camera.ray_direction(x, y);
                        let rel: [f64; 3] = std::array::from_fn(|k| f64::from(q[k]) - f64::from(camera.position[k]));
                        let dd: f64 = d.iter().map(|c| f64::from(*c).powi(2)).sum();
                        let t = (0..3).map(|k| rel[k] * f64::from(d[k])).sum::<f64>() / dd;
                        let miss: f64 = (0..3).map(|k| (rel[k] - t * f64::from(d[k])).powi(2)).sum::<f64>().sqrt();
                        if miss <= radius {
                            let (dx, dy) = ((x as f64 - px as f64).abs(), (y as f64 - py as f64).abs());
                            assert!(dx <= rx && dy <= ry, "pixel ({x}, {y}) meets the ball of {radius} around pixel ({px}, {py})'s point, beyond the reach {rx} x {ry}");
                            farthest = [farthest[0].max(dx), farthest[1].max(dy)];
                        }
                    }
                }
                // Not much wider than it must be (the box around the ball, a pixel's rounding).
                assert!(
                    rx < farthest[0] + 2.0 && ry < farthest[1] + 2.0,
                    "reach {rx} x {ry} for pixels at most {farthest:?} away"
                );
            }
        }
    }
}
