//! `rhpipe bench render` and `rhpipe bench import`.
//!
//! render: primary rays of the 8 evaluation views at 512^2 (2.1 M rays) on icospheres of
//! 81,920 and 327,680 triangles: BVH build time, `rtcIntersect1` per ray vs coherent
//! `rtcIntersect16` packets, 1 vs 2 threads, and the full `render` (attribute
//! interpolation and shading). With `python=true` (default when `.venv-bench` exists; see
//! `bench/requirements.txt`) it runs `bench/render_reference.py` on the same mesh and rays:
//! Open3D `RaycastingScene.cast_rays` and trimesh + embreex, and their triangle-id agreement.
//!
//! import: reading an OBJ and a GLB of 81,920 triangles (with vertex colours), meshes/s.
//!
//! voxelize: the 64^3 exact voxelization + geometry features of an 81,920-triangle mesh,
//! and the per-identity work of `segment` + `voxelize` (10 expressions x 15 label renders at
//! 256^2, voxelization, visibility-tested unprojection); with `python=true`,
//! `bench/voxel_reference.py` runs Open3D's `create_from_triangle_mesh_within_bounds` on the
//! same mesh and reports its time and its agreement with rhpipe's voxel set.

use anyhow::{bail, Context};
use rhpipe_geometry::shapes::icosphere;
use rhpipe_geometry::{Mesh, ViewSet};
use rhpipe_render::{camera_rays, cast_rays_packets, cast_rays_single, render, render_into, Device, Ray, INVALID_ID};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

fn pool(threads: usize) -> anyhow::Result<rayon::ThreadPool> {
    Ok(rayon::ThreadPoolBuilder::new().num_threads(threads).build()?)
}

/// Best of `repeats` wall times, seconds.
fn best_of(repeats: usize, mut f: impl FnMut()) -> f64 {
    (0..repeats)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Writes a little-endian float32 or int32 `.npy` (so the Python side reads the same rays).
fn write_npy(path: &Path, dtype: &str, shape: &[usize], bytes: &[u8]) -> anyhow::Result<()> {
    let shape_text = if shape.len() == 1 {
        format!("({},)", shape[0])
    } else {
        format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", "))
    };
    let mut header = format!("{{'descr': '{dtype}', 'fortran_order': False, 'shape': {shape_text}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut file = std::io::BufWriter::new(std::fs::File::create(path)?);
    file.write_all(b"\x93NUMPY\x01\x00")?;
    file.write_all(&(header.len() as u16).to_le_bytes())?;
    file.write_all(header.as_bytes())?;
    file.write_all(bytes)?;
    Ok(())
}

pub fn bench_render(args: &[String]) -> anyhow::Result<()> {
    let mut python = Path::new(".venv-bench/bin/python").is_file();
    let mut size = 512u32;
    for arg in args {
        match arg.split_once('=') {
            Some(("python", v)) => python = v == "true",
            Some(("size", v)) => size = v.parse().context("size=N")?,
            _ => bail!("unknown argument `{arg}`; expected python=true|false, size=N"),
        }
    }
    let device = Device::new("verbose=0")?;
    let cameras = ViewSet::Evaluation.cameras(size, size);
    let mut rays: Vec<Ray> = Vec::new();
    for camera in &cameras {
        rays.extend(camera_rays(camera).0);
    }
    let work = tempfile::tempdir()?;
    println!(
        "render benchmark: {} views at {size}x{size} = {} rays (padded to 4x4 blocks), best of 3",
        cameras.len(),
        rays.len()
    );
    println!("{:<10} {:<40} {:>10} {:>10}", "triangles", "what", "seconds", "Mrays/s");
    for level in [6u32, 7] {
        let mesh = icosphere([0.0; 3], 0.45, level);
        let tris = mesh.triangles.len();
        let build = best_of(3, || drop(device.scene(&mesh).expect("scene")));
        println!("{tris:<10} {:<40} {build:>10.4} {:>10}", "BVH build (robust, high quality)", "-");
        let scene = device.scene(&mesh)?;
        let mut rhpipe_ids = Vec::new();
        for threads in [1usize, 2] {
            let p = pool(threads)?;
            let single = p.install(|| best_of(3, || drop(cast_rays_single(&scene, &rays))));
            println!(
                "{tris:<10} {:<40} {single:>10.4} {:>10.1}",
                format!("rtcIntersect1, {threads} thread(s)"),
                rays.len() as f64 / single / 1e6
            );
            let packets = p.install(|| best_of(3, || drop(cast_rays_packets(&scene, &rays, true))));
            println!(
                "{tris:<10} {:<40} {packets:>10.4} {:>10.1}",
                format!("rtcIntersect16 coherent, {threads} thread(s)"),
                rays.len() as f64 / packets / 1e6
            );
            let full = p.install(|| best_of(3, || cameras.iter().for_each(|c| drop(render(&scene, &mesh, c)))));
            println!(
                "{tris:<10} {:<40} {full:>10.4} {:>10.1}",
                format!("render, new frames, {threads} thread(s)"),
                rays.len() as f64 / full / 1e6
            );
            let mut frame = render(&scene, &mesh, &cameras[0]);
            let reused =
                p.install(|| best_of(3, || cameras.iter().for_each(|c| render_into(&scene, &mesh, c, &mut frame))));
            println!(
                "{tris:<10} {:<40} {reused:>10.4} {:>10.1}",
                format!("render_into, reused frame, {threads} thread(s)"),
                rays.len() as f64 / reused / 1e6
            );
            if threads == 2 {
                rhpipe_ids = p
                    .install(|| cast_rays_packets(&scene, &rays, true))
                    .iter()
                    .map(|h| if h.primitive == INVALID_ID { -1i32 } else { h.primitive as i32 })
                    .collect();
            }
        }
        if python {
            let dir = work.path().join(format!("level{level}"));
            std::fs::create_dir_all(&dir)?;
            rhpipe_geometry::obj::write_obj(&mesh, &dir.join("mesh.obj"))?;
            let ray_bytes: Vec<u8> = rays
                .iter()
                .flat_map(|r| r.origin.iter().chain(r.direction.iter()).flat_map(|f| f.to_le_bytes()))
                .collect();
            write_npy(&dir.join("rays.npy"), "<f4", &[rays.len(), 6], &ray_bytes)?;
            let id_bytes: Vec<u8> = rhpipe_ids.iter().flat_map(|i| i.to_le_bytes()).collect();
            write_npy(&dir.join("rhpipe_ids.npy"), "<i4", &[rhpipe_ids.len()], &id_bytes)?;
            let out = std::process::Command::new(".venv-bench/bin/python")
                .arg("bench/render_reference.py")
                .arg(&dir)
                .output()
                .context("python")?;
            if !out.status.success() {
                println!("{tris:<10} python reference failed: {}", String::from_utf8_lossy(&out.stderr).trim());
            }
            for line in String::from_utf8_lossy(&out.stdout).lines() {
                println!("{tris:<10} {line}");
            }
        }
    }
    Ok(())
}

pub fn bench_import(_args: &[String]) -> anyhow::Result<()> {
    let mut mesh: Mesh = icosphere([0.0; 3], 0.45, 6);
    mesh.colors = Some(mesh.positions.iter().map(|p| [p[0] + 0.5, p[1] + 0.5, p[2] + 0.5]).collect());
    let work = tempfile::tempdir()?;
    let obj = work.path().join("mesh.obj");
    let glb = work.path().join("mesh.glb");
    rhpipe_geometry::obj::write_obj(&mesh, &obj)?;
    rhpipe_geometry::gltf_io::write_glb(&mesh, &glb)?;
    println!("import benchmark: {} triangles, {} vertices with colours, best of 5 (read + validate + normals + topology + encode)", mesh.triangles.len(), mesh.positions.len());
    println!("{:<8} {:>10} {:>10} {:>10}", "format", "MB", "seconds", "meshes/s");
    for path in [&obj, &glb] {
        let seconds = best_of(5, || {
            let (m, _) = rhpipe_geometry::read_mesh(path).expect("read");
            std::hint::black_box(m.topology());
            std::hint::black_box(rhpipe_geometry::encode::encode(&m));
        });
        let mb = std::fs::metadata(path)?.len() as f64 / 1e6;
        println!(
            "{:<8} {mb:>10.1} {seconds:>10.4} {:>10.1}",
            path.extension().unwrap_or_default().to_string_lossy(),
            1.0 / seconds
        );
    }
    Ok(())
}

pub fn bench_voxelize(args: &[String]) -> anyhow::Result<()> {
    let mut python = Path::new(".venv-bench/bin/python").is_file();
    for arg in args {
        match arg.split_once('=') {
            Some(("python", v)) => python = v == "true",
            _ => bail!("unknown argument `{arg}`; expected python=true|false"),
        }
    }
    // A bumpy sphere so that many triangles cut voxels at every angle.
    let mut mesh = icosphere([0.0; 3], 0.42, 6);
    for p in &mut mesh.positions {
        let f = 1.0 + 0.08 * (7.0 * p[0]).sin() * (5.0 * p[1]).cos() * (3.0 * p[2] + 1.0).sin();
        *p = p.map(|c| c * f);
    }
    mesh.compute_normals();
    mesh.vertex_labels = Some(mesh.positions.iter().map(|p| u8::from(p[2] > 0.3 && p[1] > 0.0)).collect());
    let voxelize_time = best_of(3, || drop(rhpipe_stages::voxelize::geometry_features(&mesh)));
    let (voxels, _) = rhpipe_stages::voxelize::geometry_features(&mesh);
    println!(
        "voxelize benchmark: {} triangles, {} occupied voxels of 64^3, best of 3",
        mesh.triangles.len(),
        voxels.len()
    );
    println!("{:<58} {:>10}", "what", "seconds");
    println!("{:<58} {voxelize_time:>10.4}", "rhpipe exact voxelization + 8 geometry features");
    let device = Device::new("verbose=0")?;
    let cameras = ViewSet::Segmentation.cameras(256, 256);
    let per_identity = best_of(2, || {
        for _ in 0..10 {
            let scene = device.scene(&mesh).expect("scene");
            let views: Vec<rhpipe_stages::voxelize::View> = cameras
                .iter()
                .map(|c| {
                    let frame = render(&scene, &mesh, c);
                    let eye: Vec<bool> = frame.hit.iter().zip(&frame.label).map(|(h, l)| *h && *l == 1).collect();
                    rhpipe_stages::voxelize::View { camera: c.clone(), masks: vec![eye, vec![false; 256 * 256]] }
                })
                .collect();
            let (voxels, _) = rhpipe_stages::voxelize::geometry_features(&mesh);
            drop(rhpipe_stages::voxelize::unproject(&device, &mesh, &voxels, &views, true).expect("unproject"));
        }
    });
    println!("{:<58} {per_identity:>10.4}", "segment + voxelize work of one identity (10 meshes)");
    if python {
        let work = tempfile::tempdir()?;
        rhpipe_geometry::obj::write_obj(&Mesh { vertex_labels: None, ..mesh.clone() }, &work.path().join("mesh.obj"))?;
        let bytes: Vec<u8> = voxels.iter().flat_map(|v| (*v as i32).to_le_bytes()).collect();
        write_npy(&work.path().join("rhpipe_voxels.npy"), "<i4", &[voxels.len()], &bytes)?;
        let out = std::process::Command::new(".venv-bench/bin/python")
            .arg("bench/voxel_reference.py")
            .arg(work.path())
            .output()
            .context("python")?;
        if !out.status.success() {
            println!("python reference failed: {}", String::from_utf8_lossy(&out.stderr).trim());
        }
        print!("{}", String::from_utf8_lossy(&out.stdout));
    }
    Ok(())
}
