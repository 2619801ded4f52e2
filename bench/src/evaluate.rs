//! `rhpipe bench evaluate [lpips=PATH] [python=PATH] [key=value ...]`: the `evaluate` stage's
//! time through the engine on every identity (each: 9 targets x 8 views x
//! `evaluate.image_size`, the methods of `register.methods`), with and without LPIPS; then,
//! on the first identity's renders, the floor of pure ray casting and the metrics alone,
//! beside the same metrics computed on the same renders by scikit-image + `lpips` + scipy +
//! numpy (`bench/evaluate_reference.py`) in one Python run.

use anyhow::Context;
use rhpipe_engine::Engine;
use rhpipe_engine::RunOptions;
use rhpipe_geometry::ViewSet;
use rhpipe_geometry::{encode::decode, Mesh};
use rhpipe_stages::align::AlignedMesh;
use rhpipe_stages::evaluate::{points, render_all, EvaluateConfig};
use rhpipe_stages::register::Registered;
use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::time::Instant;

fn write_f32(path: &std::path::Path, values: impl Iterator<Item = f32>) -> anyhow::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).with_context(|| path.display().to_string())?);
    for v in values {
        f.write_all(&v.to_le_bytes())?;
    }
    Ok(())
}

/// `evaluate` through the engine on every identity (`only`, `force`: the stage alone,
/// recomputed), with `keys` on top of the run's config: its wall seconds. It must reject
/// nothing, so that it evaluated every identity of `register`'s table.
fn timed_stage(engine: &Engine, keys: &[String]) -> anyhow::Result<f64> {
    let engine = crate::engine_with(engine, keys)?;
    let started = Instant::now();
    let reports =
        engine.run(&RunOptions { target: Some("evaluate".into()), only: true, force: true, ..Default::default() })?;
    let seconds = started.elapsed().as_secs_f64();
    let rejected: usize = reports.iter().flat_map(|r| r.rejected_by_code.values()).sum();
    anyhow::ensure!(rejected == 0, "evaluate rejected {rejected} identities: the benchmark times complete work only");
    Ok(seconds)
}

/// The first identity's (target, prediction) meshes, method after method in `methods`' order,
/// each method's over its scored (non-neutral) expressions in name order: what `evaluate`
/// rendered for it, read from `register`'s and `align`'s tables; and how many identities
/// `register`'s table holds.
fn first_identity_pairs(
    engine: &Engine,
    neutral: &str,
    methods: &[&str],
) -> anyhow::Result<(String, Vec<(Mesh, Mesh)>, usize)> {
    let (register, align) = (engine.read_output("register")?, engine.read_output("align")?);
    let registered = Registered::read(&register)?;
    let identities: BTreeSet<&str> = registered.iter().map(|r| r.identity).collect();
    let identity = identities.first().context("register's table is empty")?.to_string();
    let targets: BTreeMap<&str, &[u8]> = AlignedMesh::read(&align)?
        .into_iter()
        .filter(|r| r.identity == identity)
        .map(|r| (r.expression, r.mesh))
        .collect();
    let mut pairs = Vec::new();
    for method in methods {
        let mut predictions: Vec<(&str, &[u8])> = registered
            .iter()
            .filter(|r| r.identity == identity && r.method == *method && r.expression != neutral)
            .filter_map(|r| Some((r.expression, r.mesh?)))
            .collect();
        predictions.sort();
        anyhow::ensure!(!predictions.is_empty(), "identity {identity}: no `{method}` predictions");
        for (expression, prediction) in predictions {
            let target =
                targets.get(expression).with_context(|| format!("identity {identity}: no aligned `{expression}`"))?;
            pairs.push((decode(target)?, decode(prediction)?));
        }
    }
    Ok((identity, pairs, identities.len()))
}

pub fn bench_evaluate(
    engine: &Engine,
    lpips: Option<std::path::PathBuf>,
    python: Option<std::path::PathBuf>,
) -> anyhow::Result<()> {
    engine.run(&RunOptions { target: Some("register".into()), ..Default::default() })?;
    let config: EvaluateConfig = engine.tree().section("evaluate")?;
    let neutral = &engine.config().vocabulary.neutral;
    let register_config: rhpipe_stages::register::RegisterConfig = engine.tree().section("register")?;
    let methods: Vec<&str> = register_config.methods.iter().map(|m| m.name()).collect();
    let without = timed_stage(engine, &["evaluate.lpips_weights=null".to_string()])?;
    let (identity, pairs, identities) = first_identity_pairs(engine, neutral, &methods)?;
    let targets = pairs.len() / methods.len().max(1);
    let size = config.image_size;
    println!(
        "evaluate benchmark: {identities} identities, {targets} targets x 8 views x {size}^2 each, methods {}, {} shards, {} threads",
        methods.join(" + "),
        engine.config().shards,
        rayon::current_num_threads()
    );
    println!("{:<64} {:>9}", "what", "seconds");
    println!("{:<64} {:>9.2}", "rhpipe evaluate, whole stage (renders, metrics, amplitude), no LPIPS", without);
    println!("{:<64} {:>9.2}", "  per identity", without / identities.max(1) as f64);
    if let Some(weights) = &lpips {
        let with = timed_stage(engine, &[format!("evaluate.lpips_weights={}", weights.display())])?;
        println!("{:<64} {:>9.2}", "rhpipe evaluate, whole stage, with LPIPS (tch, CPU)", with);
        println!("{:<64} {:>9.2}", "  per identity", with / identities.max(1) as f64);
    }
    println!("identity {identity}, one at a time:");
    // The renders, once more, for the metrics-only comparison.
    let device = rhpipe_render::Device::new("verbose=0")?;
    let cameras = ViewSet::Evaluation.cameras(size, size);
    let mut frames = Vec::new();
    for (target, pred) in &pairs {
        let (t, p) = (
            render_all(&device, target, &cameras).map_err(anyhow::Error::msg)?,
            render_all(&device, pred, &cameras).map_err(anyhow::Error::msg)?,
        );
        frames.extend(t.into_iter().zip(p));
    }
    // The floor: the primary rays of every target and every prediction view on their
    // meshes, first hits only (Embree's `rtcIntersect16` on coherent 4x4 packets, no
    // shading, no buffers); the scenes and rays are built before the clock starts. The
    // pairs are method after method over the same targets: the first method's hold each
    // target once.
    let meshes: Vec<&Mesh> = pairs.iter().take(targets).map(|(t, _)| t).chain(pairs.iter().map(|(_, p)| p)).collect();
    let casting = ray_casting_seconds(&device, meshes.iter().copied(), &cameras)?;
    println!(
        "{:<64} {:>9.2}",
        format!("pure ray casting, the same {} views (rtcIntersect16)", meshes.len() * cameras.len()),
        casting
    );
    println!(
        "{:<64} {:>9.2}",
        "  stage per identity / ray casting",
        without / identities.max(1) as f64 / casting.max(1e-9)
    );
    let metrics_config = EvaluateConfig { lpips_weights: lpips.clone(), ..config.clone() };
    let model = rhpipe_stages::evaluate::load_lpips(&metrics_config)?;
    let started = Instant::now();
    for (i, (t, p)) in frames.iter().enumerate() {
        rhpipe_stages::evaluate::view_metrics(p, t, &cameras[i % cameras.len()], &metrics_config, model.as_ref())?;
    }
    let label = if model.is_some() {
        "rhpipe metrics only (PSNR, SSIM, LPIPS, CD, D-Err, N-Cons, IoU)"
    } else {
        "rhpipe metrics only (PSNR, SSIM, CD, D-Err, N-Cons, IoU)"
    };
    println!("{label:<64} {:>9.2}", started.elapsed().as_secs_f64());
    // Where the metrics' time goes (the same calls as view_metrics, one metric at a time).
    let time = |f: &dyn Fn(&rhpipe_render::Frame, &rhpipe_render::Frame, &rhpipe_geometry::Camera)| {
        let started = Instant::now();
        for (i, (t, p)) in frames.iter().enumerate() {
            f(p, t, &cameras[i % cameras.len()]);
        }
        started.elapsed().as_secs_f64()
    };
    let parts: [(&str, f64); 3] = [
        (
            "  of which SSIM",
            time(&|p, t, _| {
                std::hint::black_box(rhpipe_metrics::ssim(
                    &p.rgb,
                    &t.rgb,
                    size as usize,
                    size as usize,
                    config.ssim_mode,
                ));
            }),
        ),
        (
            "  of which visible Chamfer",
            time(&|p, t, camera| {
                std::hint::black_box(rhpipe_metrics::visible_chamfer(
                    points(p),
                    points(t),
                    camera,
                    config.chamfer_squared,
                ));
            }),
        ),
        (
            "  of which PSNR, D-Err, N-Cons, IoU",
            time(&|p, t, _| {
                std::hint::black_box((
                    rhpipe_metrics::psnr(&p.rgb, &t.rgb),
                    rhpipe_metrics::depth_error(&p.depth, &t.depth, &p.hit, &t.hit),
                    rhpipe_metrics::normal_consistency(&p.normal, &t.normal, &p.hit, &t.hit, config.normals_signed),
                    rhpipe_metrics::silhouette_iou(&p.hit, &t.hit),
                ));
            }),
        ),
    ];
    for (what, seconds) in parts {
        println!("{what:<64} {seconds:>9.2}");
    }
    match python {
        Some(python) => python_reference(&python, &frames, size, lpips.as_deref()),
        None => Ok(()),
    }
}

/// The seconds `rtcIntersect16` takes for the primary rays of `cameras` on each mesh.
fn ray_casting_seconds<'a>(
    device: &rhpipe_render::Device,
    meshes: impl Iterator<Item = &'a Mesh>,
    cameras: &[rhpipe_geometry::Camera],
) -> anyhow::Result<f64> {
    let rays: Vec<Vec<rhpipe_render::Ray>> = cameras.iter().map(|c| rhpipe_render::camera_rays(c).0).collect();
    let mut casting = 0.0;
    for mesh in meshes {
        let scene = device.scene(mesh)?;
        let started = Instant::now();
        for camera_rays in &rays {
            std::hint::black_box(rhpipe_render::cast_rays_packets(&scene, camera_rays, true));
        }
        casting += started.elapsed().as_secs_f64();
    }
    Ok(casting)
}

/// Runs `bench/evaluate_reference.py` on the same (target, prediction) frames; prints its table.
fn python_reference(
    python: &std::path::Path,
    frames: &[(rhpipe_render::Frame, rhpipe_render::Frame)],
    size: u32,
    lpips: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let work = tempfile::tempdir()?;
    for (i, (t, p)) in frames.iter().enumerate() {
        for (side, f) in [("target", t), ("pred", p)] {
            write_f32(&work.path().join(format!("{i:03}_{side}_rgb.bin")), f.rgb.iter().flatten().copied())?;
            write_f32(&work.path().join(format!("{i:03}_{side}_depth.bin")), f.depth.iter().copied())?;
            write_f32(&work.path().join(format!("{i:03}_{side}_normal.bin")), f.normal.iter().flatten().copied())?;
            write_f32(&work.path().join(format!("{i:03}_{side}_position.bin")), f.position.iter().flatten().copied())?;
        }
    }
    let mut command = std::process::Command::new(python);
    command.arg("bench/evaluate_reference.py").arg(work.path()).arg(frames.len().to_string()).arg(size.to_string());
    if let Some(w) = lpips {
        command.arg(w);
    }
    let out = command.output().with_context(|| format!("{} bench/evaluate_reference.py", python.display()))?;
    anyhow::ensure!(
        out.status.success(),
        "bench/evaluate_reference.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    print!("{}", String::from_utf8_lossy(&out.stdout));
    Ok(())
}
