//! Pinhole cameras in the canonical frame (`../shared/PROTOCOL.md`): glTF axes (+Y up, the
//! face looks toward +Z), cameras on a sphere looking at the origin, radius 2, vertical
//! field of view 40 degrees; camera position for yaw `a`, pitch `b`:
//! `(r sin a cos b, r sin b, r cos a cos b)` (yaw 0 is in front of the face).
//!
//! Extrinsics use OpenCV's camera axes (x right, y down, z forward): `rotation` maps world
//! to camera, so a pixel's ray direction `R^T ((u - cx)/fx, (v - cy)/fy, 1)` has a camera z
//! of exactly 1 and the ray parameter of a hit *is* its z-buffer depth.

use crate::mesh::{cross, normalize, sub};
use crate::Vec3;

#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// World-to-camera rotation, rows: camera x (right), y (down), z (forward) in world axes.
    pub rotation: [Vec3; 3],
    /// Camera centre in world coordinates.
    pub position: Vec3,
}

impl Camera {
    /// The protocol's camera at (yaw, pitch) in degrees: the orbit of radius
    /// [`CAMERA_RADIUS`] with a [`CAMERA_VFOV_DEG`] vertical field of view.
    pub fn protocol(yaw_deg: f32, pitch_deg: f32, width: u32, height: u32) -> Camera {
        Camera::orbit(yaw_deg, pitch_deg, CAMERA_RADIUS, CAMERA_VFOV_DEG, width, height)
    }

    /// The protocol's front view (yaw 0, pitch 0), `size` pixels square: the fixture's
    /// release images, thumbnails, contact sheets and `blend`.
    pub fn front(size: u32) -> Camera {
        Camera::protocol(0.0, 0.0, size, size)
    }

    /// An orbit camera looking at the origin (angles in degrees).
    pub fn orbit(yaw_deg: f32, pitch_deg: f32, radius: f32, vfov_deg: f32, width: u32, height: u32) -> Camera {
        let (a, b) = (yaw_deg.to_radians(), pitch_deg.to_radians());
        let position = [radius * a.sin() * b.cos(), radius * b.sin(), radius * a.cos() * b.cos()];
        let mut camera = Camera::look_at(position, [0.0; 3], [0.0, 1.0, 0.0], vfov_deg, width, height);
        camera.name = format!("yaw{yaw_deg:+.0}_pitch{pitch_deg:+.0}");
        camera
    }

    pub fn look_at(position: Vec3, target: Vec3, up: Vec3, vfov_deg: f32, width: u32, height: u32) -> Camera {
        let forward = normalize(sub(target, position));
        let right = normalize(cross(forward, up));
        let down = cross(forward, right);
        let fy = 0.5 * height as f32 / (0.5 * vfov_deg.to_radians()).tan();
        Camera {
            name: String::from("camera"),
            width,
            height,
            fx: fy,
            fy,
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
            rotation: [right, down, forward],
            position,
        }
    }

    /// Explicit intrinsics and extrinsics (OpenCV convention: `x_cam = R (x_world - C)`).
    #[allow(clippy::too_many_arguments)]
    pub fn from_matrices(
        name: &str,
        width: u32,
        height: u32,
        fx: f32,
        fy: f32,
        cx: f32,
        cy: f32,
        rotation: [Vec3; 3],
        position: Vec3,
    ) -> Camera {
        Camera { name: name.to_string(), width, height, fx, fy, cx, cy, rotation, position }
    }

    /// Ray direction through the centre of pixel (x, y); its camera-z component is 1.
    pub fn ray_direction(&self, x: u32, y: u32) -> Vec3 {
        let u = (x as f32 + 0.5 - self.cx) / self.fx;
        let v = (y as f32 + 0.5 - self.cy) / self.fy;
        let [r, d, f] = self.rotation;
        [r[0] * u + d[0] * v + f[0], r[1] * u + d[1] * v + f[1], r[2] * u + d[2] * v + f[2]]
    }

    /// A world point in camera coordinates (x right, y down, z = depth).
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        let q = sub(p, self.position);
        self.rotation.map(|row| row[0] * q[0] + row[1] * q[1] + row[2] * q[2])
    }

    /// [`Camera::to_camera`] in f64 from the f32 point and camera: for the bounds that must
    /// hold beyond f32 rounding (the renderer's reachable pixels, the visible Chamfer's
    /// windows).
    pub fn to_camera_wide(&self, p: Vec3) -> [f64; 3] {
        let relative: [f64; 3] = std::array::from_fn(|k| f64::from(p[k]) - f64::from(self.position[k]));
        self.rotation.map(|row| (0..3).map(|k| f64::from(row[k]) * relative[k]).sum::<f64>())
    }

    /// Pixel coordinates (continuous; pixel centres at +0.5) and depth of a world point.
    pub fn project(&self, p: Vec3) -> Option<([f32; 2], f32)> {
        let c = self.to_camera(p);
        (c[2] > 0.0).then(|| ([self.fx * c[0] / c[2] + self.cx, self.fy * c[1] / c[2] + self.cy], c[2]))
    }
}

/// Named view sets of the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ViewSet {
    /// 8 views: yaw {-45, -15, 15, 45} x pitch {-10, +15}.
    Evaluation,
    /// 15 near-frontal views: yaw {-40, -20, 0, 20, 40} x pitch {-15, 0, 15}.
    Segmentation,
}

pub const CAMERA_RADIUS: f32 = 2.0;
pub const CAMERA_VFOV_DEG: f32 = 40.0;

impl ViewSet {
    pub fn angles(self) -> Vec<(f32, f32)> {
        let (yaws, pitches): (&[f32], &[f32]) = match self {
            ViewSet::Evaluation => (&[-45.0, -15.0, 15.0, 45.0], &[-10.0, 15.0]),
            ViewSet::Segmentation => (&[-40.0, -20.0, 0.0, 20.0, 40.0], &[-15.0, 0.0, 15.0]),
        };
        pitches.iter().flat_map(|&p| yaws.iter().map(move |&y| (y, p))).collect()
    }

    pub fn cameras(self, width: u32, height: u32) -> Vec<Camera> {
        self.angles().into_iter().map(|(y, p)| Camera::protocol(y, p, width, height)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orbit_camera_follows_the_protocol() {
        let front = Camera::orbit(0.0, 0.0, 2.0, 40.0, 512, 512);
        assert_eq!(front.position, [0.0, 0.0, 2.0]);
        // The centre pixel's ray looks at the origin; depth of the origin is the radius.
        let (px, depth) = front.project([0.0; 3]).unwrap();
        assert!((px[0] - 256.0).abs() < 1e-4 && (px[1] - 256.0).abs() < 1e-4 && (depth - 2.0).abs() < 1e-6);
        // +Y is up in the image (smaller row), +X is right.
        assert!(front.project([0.0, 0.1, 0.0]).unwrap().0[1] < 256.0);
        assert!(front.project([0.1, 0.0, 0.0]).unwrap().0[0] > 256.0);
        // Vertical fov: a point at the edge of the fov projects to row 0.
        let edge = [0.0, 2.0 * (20.0f32).to_radians().tan(), 0.0];
        assert!(front.project(edge).unwrap().0[1].abs() < 1e-3);
        let side = Camera::orbit(90.0, 0.0, 2.0, 40.0, 64, 64);
        assert!((side.position[0] - 2.0).abs() < 1e-6 && side.position[2].abs() < 1e-6);
        let up = Camera::orbit(0.0, 30.0, 2.0, 40.0, 64, 64);
        assert!((up.position[1] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn ray_directions_have_unit_camera_depth_and_reproject() {
        let cam = Camera::orbit(15.0, -10.0, 2.0, 40.0, 128, 96);
        for (x, y) in [(0, 0), (127, 95), (64, 10)] {
            let d = cam.ray_direction(x, y);
            let p = [cam.position[0] + 1.7 * d[0], cam.position[1] + 1.7 * d[1], cam.position[2] + 1.7 * d[2]];
            let (px, depth) = cam.project(p).unwrap();
            assert!((depth - 1.7).abs() < 1e-5);
            assert!((px[0] - (x as f32 + 0.5)).abs() < 1e-3 && (px[1] - (y as f32 + 0.5)).abs() < 1e-3);
        }
    }

    #[test]
    fn view_sets() {
        assert_eq!(ViewSet::Evaluation.cameras(512, 512).len(), 8);
        let seg = ViewSet::Segmentation.cameras(256, 256);
        assert_eq!(seg.len(), 15);
        assert!(seg.iter().any(|c| c.name == "yaw+0_pitch+0"));
    }
}
