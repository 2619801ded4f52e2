//! `rhpipe bench retarget`: coefficients → vocabulary weights (the mapping and g_ψ) on one
//! core, and the full frame (g_ψ + the live blend of a head of 40,962 vertices, 9 targets,
//! with and without recomputing normals) on 1 and 2 threads; beside numpy doing the same (`bench/retarget_reference.py`:
//! the MLP as matrix products, the blend as `base + w @ deltas`), the way a Python pipeline
//! retargets.

use anyhow::Context;
use rhpipe_geometry::shapes::icosphere;
use rhpipe_retarget::blend::Blender;
use rhpipe_retarget::mlp::{bundled_model_path, Mlp};
use rhpipe_retarget::samples::samples;
use rhpipe_retarget::Mapping;
use rhpipe_stages::register::BlendshapeSet;
use std::path::Path;
use std::time::Instant;

fn per_second(count: usize, seconds: f64) -> f64 {
    count as f64 / seconds
}

/// A 40,962-vertex sphere with 9 smooth, localized targets (a bump each, like an expression).
fn head(targets: &[String]) -> BlendshapeSet {
    let neutral = icosphere([0.0; 3], 0.5, 6);
    let sets = targets
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let a = k as f32 * 0.7;
            let centre = [0.5 * a.cos(), 0.5 * (0.3 * a).sin(), 0.5 * a.sin()];
            let positions = neutral
                .positions
                .iter()
                .map(|p| {
                    let d2: f32 = (0..3).map(|c| (p[c] - centre[c]).powi(2)).sum();
                    let s = 0.05 * (-d2 / 0.02).exp();
                    [p[0] * (1.0 + s), p[1] * (1.0 + s), p[2] * (1.0 + s)]
                })
                .collect();
            (name.clone(), neutral.with_positions(positions))
        })
        .collect();
    BlendshapeSet { identity: "sphere".into(), neutral, targets: sets }
}

pub fn bench_retarget(args: &[String]) -> anyhow::Result<()> {
    let mut python = Path::new(".venv/bin/python").is_file();
    for arg in args {
        match arg.split_once('=') {
            Some(("python", v)) => python = v == "true",
            _ => anyhow::bail!("unknown argument `{arg}`; expected python=true|false"),
        }
    }
    let vocabulary = rhpipe_stages::release::vocabulary();
    let mapping = Mapping::default_for(&vocabulary.expressions, &vocabulary.neutral)?;
    let mlp = Mlp::load(&bundled_model_path(), &mapping.targets)?;
    let vectors = samples(1, 9, 200_000);
    let mut out = vec![0.0f32; mapping.targets.len()];
    let mut checksum = 0.0f32;
    let t = Instant::now();
    for c in &vectors {
        mapping.weights_into(c, &mut out);
        checksum += out[0];
    }
    let mapping_rate = per_second(vectors.len(), t.elapsed().as_secs_f64());
    let t = Instant::now();
    for c in &vectors {
        mlp.weights_into(c, &mut out);
        checksum += out[0];
    }
    let model_rate = per_second(vectors.len(), t.elapsed().as_secs_f64());
    let set = head(&mapping.targets);
    let vertices = set.neutral.positions.len();
    let frame = |threads: usize, with_normals: bool| -> anyhow::Result<f64> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        let frames = 600;
        let t = Instant::now();
        let targets: Vec<&rhpipe_geometry::Mesh> = set.targets.iter().map(|(_, m)| m).collect();
        let blender = Blender::new(&set.neutral, &targets).map_err(anyhow::Error::msg)?;
        let (mut w, mut positions, mut normals) = (vec![0.0f32; mapping.targets.len()], Vec::new(), Vec::new());
        pool.install(|| {
            for c in vectors.iter().take(frames) {
                mlp.weights_into(c, &mut w);
                blender.positions_into(&w, &mut positions);
                if with_normals {
                    blender.normals_into(&positions, &mut normals);
                }
                std::hint::black_box((&positions, &normals));
            }
        });
        Ok(per_second(frames, t.elapsed().as_secs_f64()))
    };
    let (positions_one, positions_two) = (frame(1, false)?, frame(2, false)?);
    let (full_one, full_two) = (frame(1, true)?, frame(2, true)?);
    println!(
        "retarget benchmark ({} coefficient vectors; a frame: g_psi + the blend of {vertices} vertices, {} targets)",
        vectors.len(),
        mapping.targets.len()
    );
    println!("{:<48} {:>12} {:>12}", "frames/s", "rhpipe", "numpy");
    let reference = if python { numpy_reference(&set, &vectors)? } else { None };
    let cell = |r: Option<f64>| r.map_or("-".to_string(), |v| format!("{v:.0}"));
    println!("{:<48} {:>12.0} {:>12}", "mapping (1 core)", mapping_rate, "-");
    println!("{:<48} {:>12.0} {:>12}", "g_psi (1 core)", model_rate, cell(reference.map(|r| r.0)));
    println!("{:<48} {:>12.0} {:>12}", "frame, vertices only, 1 thread", positions_one, cell(reference.map(|r| r.1)));
    println!("{:<48} {:>12.0} {:>12}", "frame, vertices only, 2 threads", positions_two, "-");
    println!("{:<48} {:>12.0} {:>12}", "frame, vertices + normals, 1 thread", full_one, "-");
    println!("{:<48} {:>12.0} {:>12}", "frame, vertices + normals, 2 threads", full_two, "-");
    std::hint::black_box(checksum);
    Ok(())
}

/// numpy's g_ψ frames/s and full frames/s (positions only: numpy pipelines leave normals to
/// the renderer), from `bench/retarget_reference.py`.
fn numpy_reference(
    set: &BlendshapeSet,
    vectors: &[rhpipe_retarget::arkit::Coefficients],
) -> anyhow::Result<Option<(f64, f64)>> {
    let dir = tempfile::tempdir()?;
    let base: Vec<f32> = set.neutral.positions.iter().flatten().copied().collect();
    let deltas: Vec<f32> = set
        .targets
        .iter()
        .flat_map(|(_, m)| {
            m.positions.iter().zip(&set.neutral.positions).flat_map(|(a, b)| [a[0] - b[0], a[1] - b[1], a[2] - b[2]])
        })
        .collect();
    let inputs: Vec<f32> = vectors.iter().take(20_000).flat_map(|c| c[..51].to_vec()).collect();
    std::fs::write(dir.path().join("base.f32"), base.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())?;
    std::fs::write(dir.path().join("deltas.f32"), deltas.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())?;
    std::fs::write(dir.path().join("inputs.f32"), inputs.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())?;
    let out = std::process::Command::new(".venv/bin/python")
        .arg("bench/retarget_reference.py")
        .arg(bundled_model_path())
        .arg(dir.path())
        .arg(set.targets.len().to_string())
        .env("OMP_NUM_THREADS", "1")
        .env("OPENBLAS_NUM_THREADS", "1")
        .output()
        .context("python")?;
    if !out.status.success() {
        println!("numpy reference failed: {}", String::from_utf8_lossy(&out.stderr).trim());
        return Ok(None);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let numbers: Vec<f64> = text.split_whitespace().filter_map(|w| w.parse().ok()).collect();
    Ok((numbers.len() == 2).then(|| (numbers[0], numbers[1])))
}
