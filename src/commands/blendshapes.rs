//! `rhpipe export` and `rhpipe blend`: the registered blendshapes as files people open.

use crate::args::Control;
use anyhow::Context;
use rhpipe_engine::Engine;
use rhpipe_geometry::gltf_io::write_glb_with_targets;
use rhpipe_stages::register::{blendshape_sets, BlendshapeSet};

fn sets(engine: &Engine, control: &Control) -> anyhow::Result<Vec<BlendshapeSet>> {
    sets_of(engine, control, "optim")
}

/// The blendshape sets of `method=` (else `default_method`) in `register`'s output.
pub fn sets_of(engine: &Engine, control: &Control, default_method: &str) -> anyhow::Result<Vec<BlendshapeSet>> {
    let stage = control.stage.as_deref().unwrap_or("register");
    anyhow::ensure!(stage == "register", "stage={stage}: blendshapes come from stage=register");
    let method = control.method.as_deref().unwrap_or(default_method);
    let output = engine.read_output(stage)?;
    Ok(blendshape_sets(&output, method, &engine.config().vocabulary)?)
}

/// One `<out>/<identity>.glb` per identity: the neutral as the base mesh (with its
/// colours/texture), every expression a morph target.
pub fn export(engine: &Engine, control: &Control) -> anyhow::Result<()> {
    let out = control.out.clone().context("export needs out=DIR")?;
    std::fs::create_dir_all(&out).with_context(|| out.display().to_string())?;
    let sets = sets(engine, control)?;
    anyhow::ensure!(!sets.is_empty(), "no identity has corresponded blendshapes for this method");
    for set in &sets {
        let targets = set.morph_targets();
        let path =
            rhpipe_engine::names::join_under(&out, &format!("{}.glb", set.identity)).map_err(anyhow::Error::msg)?;
        write_glb_with_targets(&set.neutral, &targets, &path)?;
        let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        println!(
            "{}  {} targets, {} vertices, {:.2} MB",
            path.display(),
            targets.len(),
            set.neutral.positions.len(),
            size as f64 / 1e6
        );
    }
    Ok(())
}

/// Renders `identity` blended with `weights` from the front (512 x 512) to a PNG, or with
/// `out=FILE.glb` writes the blended mesh.
pub fn blend(engine: &Engine, control: &Control) -> anyhow::Result<()> {
    let identity = control.identity.as_deref().context("blend needs identity=ID")?;
    let weights: Vec<(String, f32)> = control
        .weights
        .as_deref()
        .unwrap_or_default()
        .split(',')
        .filter(|s| !s.is_empty())
        .map(|pair| {
            let (name, w) = pair.split_once(':').with_context(|| format!("weights: `{pair}` is not name:weight"))?;
            Ok((name.to_string(), w.parse::<f32>().with_context(|| format!("weights: `{w}` is not a number"))?))
        })
        .collect::<anyhow::Result<_>>()?;
    let sets = sets(engine, control)?;
    let set = sets.iter().find(|s| s.identity == identity).with_context(|| {
        format!(
            "no blendshapes for identity {identity} (have: {})",
            sets.iter().map(|s| s.identity.as_str()).collect::<Vec<_>>().join(", ")
        )
    })?;
    let mesh = set.blend(&weights)?;
    let out = control.out.clone().unwrap_or_else(|| format!("{identity}_blend.png").into());
    // The blended mesh itself, for other tools (and the viewer's test: three.js must agree).
    if out.extension().is_some_and(|e| e.eq_ignore_ascii_case("glb")) {
        rhpipe_geometry::gltf_io::write_glb(&mesh, &out)?;
        println!("{}", out.display());
        return Ok(());
    }
    let device = rhpipe_render::Device::new("verbose=0")?;
    let scene = device.scene(&mesh)?;
    let camera = rhpipe_geometry::Camera::front(512);
    let frame = rhpipe_render::render(&scene, &mesh, &camera);
    frame.save_rgb_png(&out).with_context(|| out.display().to_string())?;
    println!("{}", out.display());
    Ok(())
}
