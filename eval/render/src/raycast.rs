//! Batched ray casts and per-camera renders.

use crate::embree::{set_flush_denormals, RtcRayHit, RtcRayHit16, Scene, Valid16, INVALID_ID};
use crate::frame::{Buffers, Frame};
use crate::reach::reachable_pixels;
use rayon::prelude::*;
use rhpipe_geometry::mesh::normalize;
use rhpipe_geometry::{Camera, Mesh, Vec3};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    pub origin: Vec3,
    pub direction: Vec3,
}

/// One ray's first hit, in Open3D's terms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Ray parameter of the hit (in units of the direction's length); `inf` for a miss.
    pub t_hit: f32,
    /// Triangle index, [`INVALID_ID`] for a miss.
    pub primitive: u32,
    /// Barycentrics (u, v): hit = (1-u-v) p0 + u p1 + v p2.
    pub uv: [f32; 2],
    /// Unit geometric normal (from the triangle's winding); zero for a miss.
    pub normal: Vec3,
}

const MISS: RayHit = RayHit { t_hit: f32::INFINITY, primitive: INVALID_ID, uv: [0.0; 2], normal: [0.0; 3] };

/// Casts a batch with 16-ray packets, in parallel. `coherent`: the rays of each packet are
/// neighbours (primary rays of a pixel block), which lets Embree traverse them together.
pub fn cast_rays_packets(scene: &Scene, rays: &[Ray], coherent: bool) -> Vec<RayHit> {
    let mut hits = vec![MISS; rays.len()];
    hits.par_chunks_mut(16).zip(rays.par_chunks(16)).for_each(|(out, batch)| {
        set_flush_denormals();
        let mut packet = empty_packet();
        let mut valid = Valid16([0; 16]);
        for (lane, ray) in batch.iter().enumerate() {
            set_lane(&mut packet, &mut valid, lane, ray);
        }
        scene.intersect16(&valid, &mut packet, coherent);
        for (lane, hit) in out.iter_mut().enumerate() {
            *hit = lane_hit(&packet, lane).unwrap_or(MISS);
        }
    });
    hits
}

/// Casts a batch of arbitrary (incoherent) rays.
pub fn cast_rays(scene: &Scene, rays: &[Ray]) -> Vec<RayHit> {
    cast_rays_packets(scene, rays, false)
}

/// The same with one `rtcIntersect1` call per ray (the reference for packet results, and
/// the baseline of the benchmark).
pub fn cast_rays_single(scene: &Scene, rays: &[Ray]) -> Vec<RayHit> {
    rays.par_iter()
        .map(|ray| {
            set_flush_denormals();
            let mut r = RtcRayHit {
                org: ray.origin,
                tnear: 0.0,
                dir: ray.direction,
                time: 0.0,
                tfar: f32::INFINITY,
                mask: u32::MAX,
                id: 0,
                flags: 0,
                ng: [0.0; 3],
                u: 0.0,
                v: 0.0,
                prim_id: INVALID_ID,
                geom_id: INVALID_ID,
                inst_id: INVALID_ID,
            };
            scene.intersect1(&mut r);
            if r.geom_id == INVALID_ID {
                MISS
            } else {
                RayHit { t_hit: r.tfar, primitive: r.prim_id, uv: [r.u, r.v], normal: normalize(r.ng) }
            }
        })
        .collect()
}

/// Puts `ray` in a packet lane and marks the lane valid.
fn set_lane(packet: &mut RtcRayHit16, valid: &mut Valid16, lane: usize, ray: &Ray) {
    valid.0[lane] = -1;
    packet.org_x[lane] = ray.origin[0];
    packet.org_y[lane] = ray.origin[1];
    packet.org_z[lane] = ray.origin[2];
    packet.dir_x[lane] = ray.direction[0];
    packet.dir_y[lane] = ray.direction[1];
    packet.dir_z[lane] = ray.direction[2];
}

/// A traced lane's hit, `None` for a miss.
fn lane_hit(packet: &RtcRayHit16, lane: usize) -> Option<RayHit> {
    (packet.geom_id[lane] != INVALID_ID).then(|| RayHit {
        t_hit: packet.tfar[lane],
        primitive: packet.prim_id[lane],
        uv: [packet.u[lane], packet.v[lane]],
        normal: normalize([packet.ng_x[lane], packet.ng_y[lane], packet.ng_z[lane]]),
    })
}

fn empty_packet() -> RtcRayHit16 {
    RtcRayHit16 {
        org_x: [0.0; 16],
        org_y: [0.0; 16],
        org_z: [0.0; 16],
        tnear: [0.0; 16],
        dir_x: [0.0; 16],
        dir_y: [0.0; 16],
        dir_z: [1.0; 16],
        time: [0.0; 16],
        tfar: [f32::INFINITY; 16],
        mask: [u32::MAX; 16],
        id: [0; 16],
        flags: [0; 16],
        ng_x: [0.0; 16],
        ng_y: [0.0; 16],
        ng_z: [0.0; 16],
        u: [0.0; 16],
        v: [0.0; 16],
        prim_id: [INVALID_ID; 16],
        geom_id: [INVALID_ID; 16],
        inst_id: [INVALID_ID; 16],
    }
}

/// Albedo of a mesh with neither texture nor vertex colours (light grey, so it stands out
/// from the white background).
pub const UNTEXTURED_ALBEDO: [f32; 3] = [0.7, 0.7, 0.7];

/// A camera's primary rays in packet order: each group of 16 is a 4x4 pixel block
/// (clipped at the borders and padded), with the pixel index of each ray (`usize::MAX` for
/// padding), so neighbouring rays travel together through the BVH.
pub fn camera_rays(camera: &Camera) -> (Vec<Ray>, Vec<usize>) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut rays = Vec::with_capacity(w * h + 16);
    let mut pixel_of = Vec::with_capacity(w * h + 16);
    for by in (0..h).step_by(4) {
        for bx in (0..w).step_by(4) {
            let start = rays.len();
            for y in by..(by + 4).min(h) {
                for x in bx..(bx + 4).min(w) {
                    rays.push(Ray { origin: camera.position, direction: camera.ray_direction(x as u32, y as u32) });
                    pixel_of.push(y * w + x);
                }
            }
            while (rays.len() - start) % 16 != 0 {
                rays.push(Ray { origin: camera.position, direction: camera.ray_direction(0, 0) });
                pixel_of.push(usize::MAX);
            }
        }
    }
    (rays, pixel_of)
}

/// Renders one camera: one ray per pixel centre, first hit. Each 4x4 pixel block is one
/// coherent 16-ray packet; bands of 4 rows are rendered in parallel, each writing straight
/// into its rows of the frame (no intermediate ray or hit arrays).
pub fn render(scene: &Scene, mesh: &Mesh, camera: &Camera) -> Frame {
    let mut frame = Frame::zeroed(camera.width, camera.height, Buffers::All);
    render_into(scene, mesh, camera, &mut frame);
    frame
}

/// [`render`] into an existing frame (every pixel is overwritten), so rendering many views
/// reuses the buffers instead of faulting in ~70 bytes per pixel of fresh memory each time.
pub fn render_into(scene: &Scene, mesh: &Mesh, camera: &Camera, frame: &mut Frame) {
    render_buffers_into(scene, mesh, camera, frame, Buffers::All)
}

/// [`render_into`] filling only `buffers` (the frame is replaced unless it holds exactly
/// those at the camera's size).
pub fn render_buffers_into(scene: &Scene, mesh: &Mesh, camera: &Camera, frame: &mut Frame, buffers: Buffers) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    if !frame.holds(camera.width, camera.height, buffers) {
        *frame = Frame::zeroed(camera.width, camera.height, buffers);
    }
    // Blocks outside the pixels that can hit the scene are written as misses untraced.
    let reach = reachable_pixels(camera, scene.bounds());
    frame.bands(4).into_par_iter().enumerate().for_each(|(band_index, mut band)| {
        set_flush_denormals();
        let y0 = band_index * 4;
        let rows = (h - y0).min(4);
        for x0 in (0..w).step_by(4) {
            if !reach.meets(x0..x0 + 4, y0..y0 + 4) {
                for row in 0..rows {
                    (row * w + x0..row * w + (x0 + 4).min(w)).for_each(|i| band.set_miss(i));
                }
                continue;
            }
            let mut packet = empty_packet();
            let mut valid = Valid16([0; 16]);
            for lane in 0..16 {
                let (x, y) = (x0 + lane % 4, y0 + lane / 4);
                if x < w && y < h {
                    set_lane(
                        &mut packet,
                        &mut valid,
                        lane,
                        &Ray { origin: camera.position, direction: camera.ray_direction(x as u32, y as u32) },
                    );
                }
            }
            scene.intersect16(&valid, &mut packet, true);
            for lane in 0..16 {
                if valid.0[lane] == 0 {
                    continue;
                }
                let i = (lane / 4) * w + x0 + lane % 4;
                let ray = Ray {
                    origin: camera.position,
                    direction: [packet.dir_x[lane], packet.dir_y[lane], packet.dir_z[lane]],
                };
                match lane_hit(&packet, lane).map(|hit| shade(mesh, &ray, &hit)) {
                    Some(s) => band.set(
                        i,
                        s.position,
                        s.depth,
                        s.normal,
                        s.geometric_normal,
                        s.triangle,
                        s.barycentric,
                        s.rgb,
                        s.label,
                    ),
                    None => band.set_miss(i),
                }
            }
        }
    });
}

struct Sample {
    position: Vec3,
    depth: f32,
    normal: Vec3,
    geometric_normal: Vec3,
    triangle: u32,
    barycentric: [f32; 2],
    rgb: Vec3,
    label: u8,
}

fn shade(mesh: &Mesh, ray: &Ray, hit: &RayHit) -> Sample {
    let t = hit.t_hit;
    let position = [
        ray.origin[0] + t * ray.direction[0],
        ray.origin[1] + t * ray.direction[1],
        ray.origin[2] + t * ray.direction[2],
    ];
    let tri = mesh.triangles[hit.primitive as usize];
    let [u, v] = hit.uv;
    let weights = [1.0 - u - v, u, v];
    let blend3 = |values: &[Vec3]| -> Vec3 {
        let mut out = [0.0; 3];
        for (k, &vertex) in tri.iter().enumerate() {
            for c in 0..3 {
                out[c] += weights[k] * values[vertex as usize][c];
            }
        }
        out
    };
    let normal = normalize(blend3(&mesh.normals));
    let rgb = match (&mesh.texture, &mesh.uvs, &mesh.colors) {
        (Some(texture), Some(uvs), _) => {
            let mut uv = [0.0; 2];
            for (k, &vertex) in tri.iter().enumerate() {
                uv[0] += weights[k] * uvs[vertex as usize][0];
                uv[1] += weights[k] * uvs[vertex as usize][1];
            }
            texture.sample(uv)
        }
        (_, _, Some(colors)) => blend3(colors),
        _ => UNTEXTURED_ALBEDO,
    };
    // Labels are categorical: the face's label, else the label of the nearest vertex.
    let label = match (&mesh.face_labels, &mesh.vertex_labels) {
        (Some(faces), _) => faces[hit.primitive as usize],
        (None, Some(vertices)) => {
            let nearest = (0..3).max_by(|&a, &b| weights[a].total_cmp(&weights[b])).unwrap_or(0);
            vertices[tri[nearest] as usize]
        }
        _ => 0,
    };
    // The camera's ray directions have unit camera depth, so t is the z-buffer depth.
    Sample {
        position,
        depth: t,
        normal,
        geometric_normal: hit.normal,
        triangle: hit.primitive,
        barycentric: hit.uv,
        rgb: rgb.map(|c| c.clamp(0.0, 1.0)),
        label,
    }
}
