//! Points on the neutral surface: area-weighted random draws (anchors and queries) and a
//! seed-free farthest-point layout (the `fixed_anchors` ablation).

use rhpipe_geometry::mesh::{cross, normalize, sub};
use rhpipe_geometry::rng::Rng;
use rhpipe_geometry::{Mesh, Vec3};

/// A point on a mesh: where, the face normal there, and which triangle at which
/// barycentric coordinates (so vertex attributes — colours, labels — can be carried).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    pub position: Vec3,
    pub normal: Vec3,
    pub triangle: u32,
    /// Weights of the triangle's second and third vertex (the first gets the rest).
    pub barycentric: [f32; 2],
}

/// Draws points uniformly by area (the cumulative area over triangles, in f64).
pub struct SurfaceSampler<'a> {
    mesh: &'a Mesh,
    cumulative: Vec<f64>,
}

impl<'a> SurfaceSampler<'a> {
    pub fn new(mesh: &'a Mesh) -> SurfaceSampler<'a> {
        let mut total = 0.0;
        let cumulative = mesh
            .triangles
            .iter()
            .map(|t| {
                total += f64::from(mesh.triangle_area(*t));
                total
            })
            .collect();
        SurfaceSampler { mesh, cumulative }
    }

    /// `count` points drawn from `rng`; empty for a mesh without area.
    pub fn sample(&self, count: usize, rng: &mut Rng) -> Vec<SurfacePoint> {
        let total = self.cumulative.last().copied().unwrap_or(0.0);
        if total <= 0.0 {
            return Vec::new();
        }
        (0..count)
            .map(|_| {
                let u = rng.unit_f64() * total;
                let t = self.cumulative.partition_point(|&c| c <= u).min(self.cumulative.len() - 1);
                // Uniform in the triangle: the square-root warp of two uniforms.
                let (r1, r2) = (rng.unit_f64().sqrt(), rng.unit_f64());
                let (b1, b2) = ((r1 * (1.0 - r2)) as f32, (r1 * r2) as f32);
                self.point(t as u32, [b1, b2])
            })
            .collect()
    }

    pub fn point(&self, triangle: u32, barycentric: [f32; 2]) -> SurfacePoint {
        let [a, b, c] = self.mesh.triangles[triangle as usize].map(|v| self.mesh.positions[v as usize]);
        let position = interpolate([a, b, c], barycentric);
        SurfacePoint { position, normal: normalize(cross(sub(b, a), sub(c, a))), triangle, barycentric }
    }
}

/// The point at `barycentric` (the weights of the second and third corner) of a triangle's
/// `corners`: where a [`SurfacePoint`] lands on the same triangle of moved vertices.
pub fn interpolate([a, b, c]: [Vec3; 3], [b1, b2]: [f32; 2]) -> Vec3 {
    let b0 = 1.0 - b1 - b2;
    std::array::from_fn(|k| b0 * a[k] + b1 * b[k] + b2 * c[k])
}

/// Greedy farthest-point selection of `count` of the `points` (starting from the first):
/// an even layout that depends on the geometry only, not on a seed.
pub fn farthest_points(points: &[SurfacePoint], count: usize) -> Vec<SurfacePoint> {
    if points.is_empty() {
        return Vec::new();
    }
    let mut chosen = vec![0usize];
    let mut nearest: Vec<f32> = vec![f32::INFINITY; points.len()];
    while chosen.len() < count.min(points.len()) {
        let last = points[*chosen.last().unwrap_or(&0)].position;
        let mut best = (0usize, -1.0f32);
        for (i, p) in points.iter().enumerate() {
            let d = sub(p.position, last);
            let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            if d2 < nearest[i] {
                nearest[i] = d2;
            }
            if nearest[i] > best.1 {
                best = (i, nearest[i]);
            }
        }
        chosen.push(best.0);
    }
    chosen.into_iter().map(|i| points[i]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhpipe_geometry::shapes;

    #[test]
    fn draws_lie_on_the_surface_and_follow_the_seed() {
        let mesh = shapes::icosphere([0.0; 3], 0.5, 3);
        let sampler = SurfaceSampler::new(&mesh);
        let draw = |seed| sampler.sample(500, &mut Rng::new(seed, 0));
        let a = draw(1);
        assert_eq!(a, draw(1));
        assert_ne!(a, draw(2));
        for p in &a {
            let r = rhpipe_geometry::mesh::norm(p.position);
            assert!(r > 0.49 && r <= 0.5001, "{r}");
        }
        let fps = farthest_points(&a, 50);
        assert_eq!(fps.len(), 50);
        assert_eq!(fps, farthest_points(&a, 50));
    }
}
