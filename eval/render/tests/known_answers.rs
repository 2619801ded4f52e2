//! Known-answer tests of the renderer: closed-form sphere depth and normals, one triangle's
//! edges, an empty scene, a camera inside the mesh, a textured quad, packets vs single rays,
//! closest points vs brute force.

use rhpipe_geometry::mesh::{dot, norm, normalize, sub};
use rhpipe_geometry::shapes::{icosphere, quad};
use rhpipe_geometry::{Camera, Mesh, Texture};
use rhpipe_render::embree::closest_point_on_triangle;
use rhpipe_render::*;

fn device() -> Device {
    Device::new("verbose=0").expect("Embree device")
}

/// Analytic first hit of a ray with a sphere (t along the given direction).
fn sphere_hit(origin: [f32; 3], dir: [f32; 3], radius: f32) -> Option<f32> {
    let (o, d) = (origin.map(f64::from), dir.map(f64::from));
    let a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
    let b = 2.0 * (o[0] * d[0] + o[1] * d[1] + o[2] * d[2]);
    let c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - f64::from(radius * radius);
    let disc = b * b - 4.0 * a * c;
    (disc >= 0.0).then(|| ((-b - disc.sqrt()) / (2.0 * a)) as f32).filter(|t| *t > 0.0)
}

#[test]
fn sphere_depth_and_normals_match_the_closed_form() {
    let radius = 0.5;
    let mut mesh = icosphere([0.0; 3], radius, 7);
    // The computed (area-weighted) vertex normals of an icosphere are radial only to ~1e-3
    // (its triangles are not all alike); the renderer's interpolation is tested against the
    // closed form with the exact radial vertex normals, the computed ones just below.
    let computed = mesh.normals.clone();
    mesh.normals = mesh.positions.iter().map(|p| normalize(*p)).collect();
    let worst_vertex = computed.iter().zip(&mesh.normals).map(|(a, b)| norm(sub(*a, *b))).fold(0.0f32, f32::max);
    assert!(worst_vertex < 2e-3, "computed vertex normals {worst_vertex} from radial");
    let scene = device().scene(&mesh).unwrap();
    let camera = Camera::orbit(20.0, 10.0, 2.0, 40.0, 256, 256);
    let frame = render(&scene, &mesh, &camera);
    let (mut checked, mut worst_depth, mut worst_normal) = (0, 0.0f32, 0.0f32);
    for y in 0..camera.height {
        for x in 0..camera.width {
            let i = frame.index(x, y);
            let dir = camera.ray_direction(x, y);
            let analytic = sphere_hit(camera.position, dir, radius);
            // Away from the silhouette (where a chord and the sphere part ways), hit masks agree.
            let Some(t) = analytic else { continue };
            let p = [camera.position[0] + t * dir[0], camera.position[1] + t * dir[1], camera.position[2] + t * dir[2]];
            let n = normalize(p);
            let incidence = -dot(n, normalize(dir));
            if incidence < 0.3 {
                continue;
            }
            assert!(frame.hit[i], "pixel ({x},{y}) should hit");
            worst_depth = worst_depth.max((frame.depth[i] - t).abs());
            worst_normal = worst_normal.max(norm(sub(frame.normal[i], n)));
            checked += 1;
        }
    }
    assert!(checked > 20_000, "{checked}");
    assert!(worst_depth < 1e-4, "depth error {worst_depth}");
    assert!(worst_normal < 1e-4, "normal error {worst_normal}");
    // Misses: depth inf, invalid triangle, white.
    let corner = frame.index(0, 0);
    assert!(
        !frame.hit[corner]
            && frame.depth[corner].is_infinite()
            && frame.triangle[corner] == INVALID_ID
            && frame.rgb[corner] == [1.0; 3]
    );
}

#[test]
fn one_triangle_edges_hit_and_miss_and_shared_edges_have_no_cracks() {
    let mesh = quad(0.0, 1.0, 0.0, 1.0, 0.0);
    let scene = device().scene(&mesh).unwrap();
    let down = |x: f32, y: f32| Ray { origin: [x, y, 1.0], direction: [0.0, 0.0, -1.0] };
    let hits = cast_rays(
        &scene,
        &[down(0.5, 0.5), down(0.001, 0.5), down(-0.001, 0.5), down(0.5, 1.001), down(0.999, 0.999), down(1.001, 0.5)],
    );
    let hit: Vec<bool> = hits.iter().map(|h| h.primitive != INVALID_ID).collect();
    assert_eq!(hit, vec![true, true, false, false, true, false]);
    assert!((hits[0].t_hit - 1.0).abs() < 1e-6 && (hits[0].normal[2] - 1.0).abs() < 1e-6);
    assert!(hits[2].t_hit.is_infinite());
    // Exactly on the diagonal shared by the two triangles: robust mode never misses.
    let diagonal: Vec<Ray> =
        (0..=1000).map(|i| down(i as f32 / 1000.0 * 0.998 + 0.001, i as f32 / 1000.0 * 0.998 + 0.001)).collect();
    assert!(cast_rays(&scene, &diagonal).iter().all(|h| h.primitive != INVALID_ID));
    // Barycentrics: hit = (1-u-v) p0 + u p1 + v p2.
    let h = cast_rays(&scene, &[down(0.7, 0.2)])[0];
    let [a, b, c] = mesh.triangles[h.primitive as usize].map(|i| mesh.positions[i as usize]);
    let (u, v) = (h.uv[0], h.uv[1]);
    let p = [0, 1].map(|k| (1.0 - u - v) * a[k] + u * b[k] + v * c[k]);
    assert!((p[0] - 0.7).abs() < 1e-6 && (p[1] - 0.2).abs() < 1e-6);
}

#[test]
fn empty_scene_misses_everything() {
    let scene = device().scene(&Mesh::default()).unwrap();
    let camera = Camera::orbit(0.0, 0.0, 2.0, 40.0, 32, 32);
    let frame = render(&scene, &Mesh::default(), &camera);
    assert!(frame.hit.iter().all(|h| !h));
    assert!(scene.closest_point([0.0; 3], 10.0).is_none());
}

#[test]
fn camera_inside_the_mesh_sees_the_inside_at_the_radius() {
    let mesh = icosphere([0.0; 3], 0.5, 6);
    let scene = device().scene(&mesh).unwrap();
    let camera = Camera::look_at([0.0; 3], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], 90.0, 64, 64);
    let frame = render(&scene, &mesh, &camera);
    assert!(frame.hit.iter().all(|h| *h));
    for y in 0..64 {
        for x in 0..64 {
            let i = frame.index(x, y);
            assert!((norm(frame.position[i]) - 0.5).abs() < 2e-4, "{:?}", frame.position[i]);
        }
    }
}

#[test]
fn textured_quad_shows_its_texture() {
    // 4x4 texture with distinct colours; the quad fills [-0.4, 0.4]^2 facing the camera.
    let mut rgba = Vec::new();
    for ty in 0..4u8 {
        for tx in 0..4u8 {
            rgba.extend([tx * 60 + 10, ty * 60 + 10, 200 - tx * 20 - ty * 20, 255]);
        }
    }
    let mut mesh = quad(-0.4, 0.4, -0.4, 0.4, 0.0);
    mesh.texture = Some(Texture { width: 4, height: 4, rgba: rgba.clone() });
    let scene = device().scene(&mesh).unwrap();
    let camera = Camera::orbit(0.0, 0.0, 2.0, 40.0, 256, 256);
    let frame = render(&scene, &mesh, &camera);
    for ty in 0..4 {
        for tx in 0..4 {
            // The world point at the centre of texel (tx, ty); v runs down from y = 0.4.
            let world = [-0.4 + 0.8 * (tx as f32 + 0.5) / 4.0, 0.4 - 0.8 * (ty as f32 + 0.5) / 4.0, 0.0];
            let (px, _) = camera.project(world).unwrap();
            let i = frame.index(px[0] as u32, px[1] as u32);
            let expected = [0, 1, 2].map(|c| rgba[(ty * 4 + tx) * 4 + c] as f32 / 255.0);
            for c in 0..3 {
                assert!(
                    (frame.rgb[i][c] - expected[c]).abs() < 0.03,
                    "texel ({tx},{ty}) channel {c}: {:?} vs {expected:?}",
                    frame.rgb[i]
                );
            }
        }
    }
    let dir = tempfile::tempdir().unwrap();
    frame.save_pngs(dir.path(), "quad", 1e-4).unwrap();
    let back = image::open(dir.path().join("quad_rgb.png")).unwrap().to_rgb8();
    assert_eq!(back.dimensions(), (256, 256));
    assert!(dir.path().join("quad_depth.png").is_file() && dir.path().join("quad_mask.png").is_file());
}

#[test]
fn packets_equal_single_rays_on_lots_of_rays() {
    let mesh = icosphere([0.05, -0.02, 0.01], 0.45, 5);
    let scene = device().scene(&mesh).unwrap();
    // A deterministic scatter of rays from a shell towards jittered points near the sphere.
    let mut state = 0x2545F4914F6CDD1Du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    };
    let rays: Vec<Ray> = (0..100_000)
        .map(|_| {
            let origin = normalize([next(), next(), next()]).map(|c| c * 2.0);
            let target = [next() * 0.6, next() * 0.6, next() * 0.6];
            Ray { origin, direction: sub(target, origin) }
        })
        .collect();
    let packets = cast_rays(&scene, &rays);
    let single = cast_rays_single(&scene, &rays);
    let hits = packets.iter().filter(|h| h.primitive != INVALID_ID).count();
    assert!(hits > 40_000, "{hits}");
    for (p, s) in packets.iter().zip(&single) {
        assert_eq!(p.primitive, s.primitive);
        assert!(p.t_hit == s.t_hit || (p.t_hit - s.t_hit).abs() <= 1e-6 * s.t_hit.abs());
    }
}

#[test]
fn closest_points_match_brute_force() {
    let mesh = icosphere([0.0; 3], 0.5, 3);
    let scene = device().scene(&mesh).unwrap();
    for i in 0..200 {
        let f = i as f32;
        let q = [(f * 0.37).sin() * 0.9, (f * 0.91).cos() * 0.9, (f * 0.13).sin() * 0.9];
        let (p, _, d) = scene.closest_point(q, 10.0).unwrap();
        let brute = mesh
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|v| mesh.positions[v as usize]);
                norm(sub(closest_point_on_triangle(q, a, b, c), q))
            })
            .fold(f32::INFINITY, f32::min);
        assert!((d - brute).abs() < 1e-6, "{d} vs {brute}");
        assert!((norm(sub(p, q)) - d).abs() < 1e-5);
    }
    // Outside the search radius: nothing.
    assert!(scene.closest_point([0.0, 0.0, 3.0], 1.0).is_none());
}

#[test]
fn a_surface_render_is_the_full_render_without_its_other_buffers() {
    let device = device();
    let mut mesh = icosphere([0.0; 3], 0.5, 3);
    mesh.colors = Some(mesh.positions.iter().map(|p| [0.5 + p[0], 0.5, 0.5 - p[1]]).collect());
    mesh.vertex_labels = Some((0..mesh.positions.len()).map(|i| (i % 3) as u8).collect());
    let scene = device.scene(&mesh).unwrap();
    let camera = Camera::orbit(30.0, -10.0, 2.0, 40.0, 37, 29);
    let full = render(&scene, &mesh, &camera);
    // Into a reused full frame of another size, then into its own reused frame again.
    let mut surface = render(&scene, &mesh, &Camera::orbit(0.0, 0.0, 2.0, 40.0, 8, 8));
    for _ in 0..2 {
        render_buffers_into(&scene, &mesh, &camera, &mut surface, Buffers::Surface);
        assert_eq!(
            (
                surface.hit.clone(),
                surface.depth.clone(),
                surface.position.clone(),
                surface.normal.clone(),
                surface.rgb.clone()
            ),
            (full.hit.clone(), full.depth.clone(), full.position.clone(), full.normal.clone(), full.rgb.clone())
        );
        assert!(
            surface.geometric_normal.is_empty()
                && surface.triangle.is_empty()
                && surface.barycentric.is_empty()
                && surface.label.is_empty()
        );
    }
    assert!(full.hit.iter().any(|h| *h) && full.label.contains(&2), "the view sees the sphere and its labels");
    // Back to every buffer: the frame is rebuilt with them.
    render_into(&scene, &mesh, &camera, &mut surface);
    assert_eq!(surface, full);
}
