//! `rhpipe retarget`, `rhpipe retarget-train` and `rhpipe retarget-take`: human face tracking
//! drives the registered blendshapes (paper Sec. 3.5; the library is `retarget/`).

use super::blendshapes::sets_of;
use crate::args::CommandKeys;
use crate::args::Control;
use anyhow::Context;
use rhpipe_engine::Engine;
use rhpipe_geometry::gltf_io::{write_animated_glb, WeightsAnimation};
use rhpipe_geometry::{Camera, Mesh, Vec3};
use rhpipe_retarget::blend::Blender;
use rhpipe_retarget::mlp::{bundled_model_path, Mlp};
use rhpipe_retarget::pose;
use rhpipe_retarget::{mapping, perform, read_take, synthetic, Options, Performance, Weighting};
use rhpipe_stages::register::BlendshapeSet;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The keys only the retarget commands take (the rest are the usual control keys and
/// config overrides).
pub const KEYS: [&str; 14] = [
    "input",
    "fps",
    "mapping",
    "model",
    "smoothing",
    "pose_zero",
    "frames",
    "size",
    "takes",
    "seed",
    "steps",
    "consistency_weight",
    "hidden",
    "rig",
];

/// Where a file was written, atomically (a temporary file beside it, then renamed).
fn write_atomically(path: &Path, write: impl FnOnce(&Path) -> anyhow::Result<()>) -> anyhow::Result<()> {
    let temporary =
        path.with_extension(format!("{}.partial", path.extension().and_then(|e| e.to_str()).unwrap_or_default()));
    write(&temporary)?;
    std::fs::rename(&temporary, path).with_context(|| path.display().to_string())
}

/// `rhpipe retarget-take out=FILE.csv|FILE.jsonl`: the built-in synthetic performance.
pub fn write_take(control: &Control) -> anyhow::Result<()> {
    let out = control
        .out
        .clone()
        .context("retarget-take needs out=FILE.csv (Live Link Face) or out=FILE.jsonl (MediaPipe)")?;
    let frames = synthetic::frames();
    match out.extension().and_then(|e| e.to_str()) {
        Some("csv") => synthetic::write_live_link_csv(&out, synthetic::FPS, frames),
        Some("jsonl") => synthetic::write_mediapipe_jsonl(&out, frames),
        _ => anyhow::bail!("out={}: expected a .csv or .jsonl file", out.display()),
    }
    .with_context(|| out.display().to_string())?;
    println!("{}", out.display());
    Ok(())
}

/// What turns the take's coefficients into weights: `model=none` the mapping alone, else g_ψ
/// (the committed one unless `model=FILE`).
fn weighting(engine: &Engine, keys: &CommandKeys) -> anyhow::Result<(Weighting, String)> {
    let vocabulary = &engine.config().vocabulary;
    let mapping_file = keys.path("mapping");
    let mapping = mapping::load(mapping_file.as_ref(), &vocabulary.expressions, &vocabulary.neutral)?;
    Ok(match keys.text("model") {
        Some("none") => (Weighting::Mapping(mapping), "none (the mapping alone)".to_string()),
        other => {
            let path = other.map(PathBuf::from).unwrap_or_else(bundled_model_path);
            let mlp = Mlp::load(&path, &mapping.targets)?;
            (Weighting::Model { mapping, mlp }, path.display().to_string())
        }
    })
}

/// The head's pivot: the bottom centre of the neutral's bounding box (where the neck is on a
/// canonically aligned head).
fn neck_pivot(mesh: &Mesh) -> Vec3 {
    let (lo, hi) = mesh.bounds();
    [0.5 * (lo[0] + hi[0]), lo[1], 0.5 * (lo[2] + hi[2])]
}

/// `rhpipe retarget input=TAKE identity=ID|all [method=reghead] ... out=DIR`.
pub fn retarget(engine: &Engine, control: &Control, keys: &CommandKeys) -> anyhow::Result<()> {
    let input =
        keys.path("input").context("retarget needs input=TAKE.csv (Live Link Face) or input=TAKE.jsonl (MediaPipe)")?;
    let out = control.out.clone().context("retarget needs out=DIR")?;
    let take = read_take(&input, keys.number("fps")?)?;
    let (weighting, model) = weighting(engine, keys)?;
    let options = Options {
        pose_zero: keys.number("pose_zero")?.unwrap_or(0),
        smoothing: keys.number("smoothing")?.unwrap_or(0.0),
    };
    anyhow::ensure!(options.smoothing >= 0.0, "smoothing={}: seconds, 0 or more", options.smoothing);
    let started = std::time::Instant::now();
    let performance = perform(&take, &weighting, options).map_err(anyhow::Error::msg)?;
    let latency = started.elapsed().as_secs_f64() / take.frames.len() as f64;
    let sets = identities(engine, control, &performance.targets)?;
    std::fs::create_dir_all(&out).with_context(|| out.display().to_string())?;
    write_weights_parquet(&performance, &out.join("weights.parquet"))?;
    write_atomically(&out.join("weights.csv"), |p| write_weights_csv(&performance, p))?;
    let mut pivots = BTreeMap::new();
    for set in &sets {
        let pivot = neck_pivot(&set.neutral);
        let animation = WeightsAnimation {
            times: performance.times.clone(),
            weights: performance.weights.clone(),
            rotations: performance.rotations.clone(),
            pivot,
        };
        let path =
            rhpipe_engine::names::join_under(&out, &format!("{}.glb", set.identity)).map_err(anyhow::Error::msg)?;
        write_atomically(&path, |p| Ok(write_animated_glb(&set.neutral, &set.morph_targets(), &animation, p)?))?;
        println!("{}  {} frames, {} targets", path.display(), performance.times.len(), performance.targets.len());
        pivots.insert(set.identity.clone(), pivot);
    }
    let size: u32 = keys.number("size")?.unwrap_or(192);
    let shown = strip_frames(performance.times.len(), keys.text("frames").unwrap_or("8"))?;
    let strip = out.join("strip.png");
    write_atomically(&strip, |p| render_strip(&sets, &performance, &shown, size, p))?;
    let summary = serde_json::json!({
        "input": input.display().to_string(),
        "fps": take.fps,
        "frames": take.frames.len(),
        "seconds": performance.times.last().copied().unwrap_or(0.0),
        "method": control.method.as_deref().unwrap_or("reghead"),
        "mapping": keys.text("mapping").unwrap_or("(built-in default)"),
        "model": model,
        "targets": performance.targets,
        "pose": performance.rotations.is_some(),
        "pose_zero": options.pose_zero,
        "smoothing_seconds": options.smoothing,
        "pivots": pivots,
        "strip_frames": shown,
        "weights_microseconds_per_frame": latency * 1e6,
    });
    let summary_path = out.join("retarget.json");
    write_atomically(&summary_path, |p| Ok(std::fs::write(p, serde_json::to_string_pretty(&summary)? + "\n")?))?;
    println!(
        "{}  ({} identities x {} frames; weights {:.1} µs a frame)",
        strip.display(),
        sets.len(),
        shown.len(),
        latency * 1e6
    );
    println!("{}", summary_path.display());
    Ok(())
}

/// The identities to drive (`identity=ID`, `identity=ID,ID,...`, or `all`: every identity with
/// every target).
fn identities(engine: &Engine, control: &Control, targets: &[String]) -> anyhow::Result<Vec<BlendshapeSet>> {
    let all = sets_of(engine, control, "reghead")?;
    let complete = |s: &BlendshapeSet| targets.iter().all(|t| s.targets.iter().any(|(n, _)| n == t));
    match control.identity.as_deref().unwrap_or("all") {
        "all" => {
            let (keep, partial): (Vec<_>, Vec<_>) = all.into_iter().partition(complete);
            for set in &partial {
                tracing::warn!(
                    "identity {}: not every vocabulary target is corresponded; not retargeted",
                    set.identity
                );
            }
            anyhow::ensure!(!keep.is_empty(), "no identity has every vocabulary target");
            // Sorted by identity (blendshape_sets' order), so the strip's rows are stable.
            Ok(keep)
        }
        list => {
            let names: Vec<String> = all.iter().map(|s| s.identity.clone()).collect();
            let mut by_name: BTreeMap<String, BlendshapeSet> =
                all.into_iter().map(|s| (s.identity.clone(), s)).collect();
            let mut chosen = Vec::new();
            for id in list.split(',') {
                let set = by_name
                    .remove(id)
                    .with_context(|| format!("no blendshapes for identity {id} (have: {})", names.join(", ")))?;
                anyhow::ensure!(complete(&set), "identity {id}: not every vocabulary target is corresponded");
                chosen.push(set);
            }
            Ok(chosen)
        }
    }
}

/// The strip's frames: `frames=N`, N indices spread over the take (first and last
/// included), or `frames=I,J,...`, those frames.
fn strip_frames(frames: usize, spec: &str) -> anyhow::Result<Vec<usize>> {
    if spec.contains(',') {
        let chosen: Vec<usize> = spec
            .split(',')
            .map(|f| f.trim().parse().map_err(|_| anyhow::anyhow!("frames={spec}: `{f}` is not a frame index")))
            .collect::<anyhow::Result<_>>()?;
        if let Some(f) = chosen.iter().find(|&&f| f >= frames) {
            anyhow::bail!("frames={spec}: frame {f} is past the take's last frame ({})", frames - 1);
        }
        return Ok(chosen);
    }
    let count: usize = spec.parse().map_err(|_| anyhow::anyhow!("frames={spec}: a count or a list of frames"))?;
    let count = count.clamp(1, frames);
    if count == 1 {
        return Ok(vec![0]);
    }
    Ok((0..count).map(|k| (k * (frames - 1) + (count - 1) / 2) / (count - 1)).collect())
}

/// A character posed frame by frame: its live blend and a working copy of its mesh (colours,
/// texture) whose vertices and normals each frame overwrites.
pub struct Poser {
    blender: Blender,
    pub mesh: Mesh,
    pivot: Vec3,
}

impl Poser {
    /// `targets` in the performance's order (every one must be in the set).
    pub fn new(set: &BlendshapeSet, targets: &[String]) -> anyhow::Result<Poser> {
        let meshes = targets
            .iter()
            .map(|t| set.targets.iter().find(|(n, _)| n == t).map(|(_, m)| m))
            .collect::<Option<Vec<_>>>()
            .with_context(|| format!("identity {}: not every vocabulary target is corresponded", set.identity))?;
        let blender = Blender::new(&set.neutral, &meshes).map_err(anyhow::Error::msg)?;
        Ok(Poser { blender, mesh: set.neutral.clone(), pivot: neck_pivot(&set.neutral) })
    }

    /// The mesh at frame `frame`: blended, then turned about the pivot.
    pub fn pose(&mut self, performance: &Performance, frame: usize) -> &Mesh {
        self.blender.positions_into(&performance.weights[frame], &mut self.mesh.positions);
        if let Some(rotation) = performance.rotations.as_ref().map(|r| r[frame]) {
            let c = self.pivot;
            for p in &mut self.mesh.positions {
                let r = pose::rotate(rotation, [p[0] - c[0], p[1] - c[1], p[2] - c[2]]);
                *p = [r[0] + c[0], r[1] + c[1], r[2] + c[2]];
            }
        }
        self.blender.normals_into(&self.mesh.positions, &mut self.mesh.normals);
        &self.mesh
    }
}

/// One row per identity, one column per shown frame: each the posed mesh from the front,
/// shaded by a light above the camera.
fn render_strip(
    sets: &[BlendshapeSet],
    performance: &Performance,
    shown: &[usize],
    size: u32,
    path: &Path,
) -> anyhow::Result<()> {
    let device = rhpipe_render::Device::new("verbose=0")?;
    let camera = Camera::front(size);
    let light = {
        let l = [0.35f32, 0.5, 1.0];
        let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
        l.map(|c| c / n)
    };
    let mut canvas =
        image::RgbImage::from_pixel(size * shown.len() as u32, size * sets.len() as u32, image::Rgb([255; 3]));
    for (row, set) in sets.iter().enumerate() {
        let mut poser = Poser::new(set, &performance.targets)?;
        for (column, &frame) in shown.iter().enumerate() {
            let mesh = poser.pose(performance, frame);
            let scene = device.scene(mesh)?;
            let rendered = rhpipe_render::render(&scene, mesh, &camera);
            let cell = image::RgbImage::from_raw(size, size, rendered.shaded_rgb8(light)).context("a frame's size")?;
            image::imageops::replace(&mut canvas, &cell, (column as u32 * size) as i64, (row as u32 * size) as i64);
        }
    }
    canvas.save_with_format(path, image::ImageFormat::Png).with_context(|| path.display().to_string())
}

/// The weights' columns: `frame`, `time`, one per target, the head quaternion (null
/// without a pose). docs/retargeting.md lists them.
fn weight_columns(performance: &Performance) -> Vec<String> {
    let mut names = vec!["frame".to_string(), "time".to_string()];
    names.extend(performance.targets.iter().cloned());
    names.extend(["head_x", "head_y", "head_z", "head_w"].map(String::from));
    names
}

fn write_weights_parquet(performance: &Performance, path: &Path) -> anyhow::Result<()> {
    use rhpipe_engine::arrow::array::{ArrayRef, Float32Array, UInt32Array};
    use rhpipe_engine::arrow::datatypes::{DataType, Field, Schema};
    use std::sync::Arc;
    let names = weight_columns(performance);
    let n = performance.times.len();
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from_iter_values(0..n as u32)),
        Arc::new(Float32Array::from(performance.times.clone())),
    ];
    for t in 0..performance.targets.len() {
        columns.push(Arc::new(Float32Array::from_iter_values(performance.weights.iter().map(|w| w[t]))));
    }
    for k in 0..4 {
        let values: Vec<Option<f32>> = match &performance.rotations {
            Some(r) => r.iter().map(|q| Some(q[k])).collect(),
            None => vec![None; n],
        };
        columns.push(Arc::new(Float32Array::from(values)));
    }
    let fields: Vec<Field> = names
        .iter()
        .enumerate()
        .map(|(i, name)| match i {
            0 => Field::new(name, DataType::UInt32, false),
            i if i >= names.len() - 4 => Field::new(name, DataType::Float32, true),
            _ => Field::new(name, DataType::Float32, false),
        })
        .collect();
    let table = rhpipe_engine::arrow::record_batch::RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)?;
    rhpipe_engine::store::write_parquet_atomic(path, &table)?;
    Ok(())
}

fn write_weights_csv(performance: &Performance, path: &Path) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).with_context(|| path.display().to_string())?);
    writeln!(out, "{}", weight_columns(performance).join(","))?;
    for (i, (time, weights)) in performance.times.iter().zip(&performance.weights).enumerate() {
        write!(out, "{i},{time}")?;
        for w in weights {
            write!(out, ",{w}")?;
        }
        match performance.rotations.as_ref().map(|r| r[i]) {
            Some(q) => write!(out, ",{},{},{},{}", q[0], q[1], q[2], q[3])?,
            None => write!(out, ",,,,")?,
        }
        writeln!(out)?;
    }
    Ok(out.flush()?)
}

/// `rhpipe retarget-train [out=FILE] [takes=A.csv,B.jsonl] [seed=7] [steps=4000] ...`.
#[cfg(feature = "torch")]
pub fn train(engine: &Engine, control: &Control, keys: &CommandKeys, command_line: &str) -> anyhow::Result<()> {
    use rhpipe_retarget::rig::{bundled_rig_path, HumanRig};
    use rhpipe_retarget::samples::{samples, HELD_OUT_STREAM};
    use rhpipe_retarget::train::{train, TrainConfig};
    let vocabulary = &engine.config().vocabulary;
    let defaults = TrainConfig::default();
    let config = TrainConfig {
        seed: keys.number("seed")?.unwrap_or(defaults.seed),
        steps: keys.number("steps")?.unwrap_or(defaults.steps),
        hidden: keys.number("hidden")?.unwrap_or(defaults.hidden),
        consistency_weight: keys.number("consistency_weight")?.unwrap_or(defaults.consistency_weight),
        ..defaults
    };
    let rig_path = keys.path("rig").unwrap_or_else(bundled_rig_path);
    let gram = HumanRig::load(&rig_path)?.gram();
    let load_mapping = || mapping::load(keys.path("mapping").as_ref(), &vocabulary.expressions, &vocabulary.neutral);
    let mapping = load_mapping()?;
    let mut vectors = samples(config.seed, 0, config.sampled);
    for take in keys.text("takes").unwrap_or_default().split(',').filter(|t| !t.is_empty()) {
        let take = read_take(Path::new(take), None)?;
        vectors.extend(take.frames.iter().map(|f| f.coefficients));
    }
    let started = std::time::Instant::now();
    let mut file = train(&mapping, &gram, &vectors, &config)?;
    let seconds = started.elapsed().as_secs_f64();
    let held_out = samples(config.seed, HELD_OUT_STREAM, 4000);
    let by_mapping = rhpipe_retarget::score(&Weighting::Mapping(load_mapping()?), &mapping, &gram, &held_out);
    let mlp = Mlp::from_file(&file).map_err(anyhow::Error::msg)?;
    let by_model =
        rhpipe_retarget::score(&Weighting::Model { mapping: load_mapping()?, mlp }, &mapping, &gram, &held_out);
    file.training = serde_json::json!({
        "command": command_line,
        "config": config,
        "vectors": vectors.len(),
        "seconds": (seconds * 10.0).round() / 10.0,
        "held_out": {"vectors": held_out.len(), "mapping": by_mapping, "g_psi": by_model},
    });
    let out = control.out.clone().unwrap_or_else(bundled_model_path);
    write_atomically(&out, |p| Ok(std::fs::write(p, serde_json::to_string(&file)? + "\n")?))?;
    println!("held-out consistency (cm²): mapping {:.5}, g_psi {:.5}", by_mapping.consistency, by_model.consistency);
    println!("held-out teacher MSE: g_psi {:.5}", by_model.teacher_mse);
    println!("{}  ({:.1} s)", out.display(), seconds);
    Ok(())
}

#[cfg(not(feature = "torch"))]
pub fn train(_: &Engine, _: &Control, _: &CommandKeys, _: &str) -> anyhow::Result<()> {
    anyhow::bail!(
        "retarget-train needs libtorch: this rhpipe was built without the `torch` feature (retarget itself works)"
    )
}
