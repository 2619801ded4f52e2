//! The static site: page, three.js, `manifest.json`, GLBs.

use crate::ViewError;
use rhpipe_engine::names::join_under;
use rhpipe_engine::Engine;
use rhpipe_geometry::gltf_io::{write_glb, write_glb_with_targets};
use rhpipe_geometry::Mesh;
use rhpipe_stages::register::{blendshape_sets, BlendshapeSet, Method, RegisterConfig};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The page, compiled into the binary (so `rhpipe view` needs no source checkout).
const PAGE: [(&str, &str); 3] = [
    ("index.html", include_str!("../web/index.html")),
    ("viewer.js", include_str!("../web/viewer.js")),
    ("viewer.css", include_str!("../web/viewer.css")),
];

/// The files of npm `three` the page imports (its import map points at `vendor/three/`).
const THREE_FILES: [&str; 7] = [
    "LICENSE",
    "build/three.module.js",
    "build/three.core.js",
    "examples/jsm/loaders/GLTFLoader.js",
    "examples/jsm/utils/BufferGeometryUtils.js",
    "examples/jsm/utils/SkeletonUtils.js",
    "examples/jsm/controls/OrbitControls.js",
];

/// The method name under which the fixture's ground truth is shown.
pub const GROUND_TRUTH: &str = "ground_truth";

pub struct ViewOptions {
    pub out: PathBuf,
    /// Methods to show (default: `register.methods`), in this order.
    pub methods: Option<Vec<String>>,
    /// Identities to show (default: every identity with blendshapes).
    pub identities: Option<Vec<String>>,
    /// A folder of animated GLBs (`rhpipe retarget`'s out) to play.
    pub animations: Option<PathBuf>,
    /// npm `three`'s folder.
    pub three: PathBuf,
}

impl ViewOptions {
    /// Where `scripts/setup.sh` installs three.js.
    pub fn default_three() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../.tools/node_modules/three")
    }
}

/// What was written.
pub struct Site {
    pub index: PathBuf,
    pub methods: Vec<String>,
    pub identities: usize,
    /// Per written GLB, its path relative to the site and its size in bytes.
    pub glbs: Vec<(String, u64)>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ViewError + '_ {
    move |source| ViewError::Io { path: path.to_path_buf(), source }
}

/// Joins `relative` (slash-separated safe names) under `root`.
fn under(root: &Path, relative: &str) -> Result<PathBuf, ViewError> {
    let mut path = root.to_path_buf();
    for part in relative.split('/') {
        path = join_under(&path, part).map_err(|e| ViewError::Data(e.to_string()))?;
    }
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(io(parent))?;
    }
    Ok(path)
}

/// The canonical-frame ground truth of `identity` as a blendshape set, when the fixture's
/// truth is there and in one topology: the truth is in the neutral input's frame, so it is
/// moved by the neutral's `align` transform (column-major 4x4).
fn ground_truth(root: &Path, identity: &str, transform: &[f64], engine: &Engine) -> Option<BlendshapeSet> {
    let vocabulary = &engine.config().vocabulary;
    let moved = |mesh: Mesh| {
        let m = transform;
        let positions = mesh
            .positions
            .iter()
            .map(|p| {
                let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
                std::array::from_fn(|r| (m[r] * x + m[4 + r] * y + m[8 + r] * z + m[12 + r]) as f32)
            })
            .collect();
        mesh.with_positions(positions)
    };
    let read = |expression: &str| {
        let path = root.join(identity).join(format!("{expression}.glb"));
        rhpipe_geometry::read_mesh(&path).ok().map(|(mesh, _)| moved(mesh))
    };
    let neutral = read(&vocabulary.neutral)?;
    let mut targets = Vec::new();
    for expression in vocabulary.expressions.iter().filter(|e| **e != vocabulary.neutral) {
        let mesh = read(expression).filter(|m| neutral.shares_topology_with(m));
        match mesh {
            Some(mesh) => targets.push((expression.clone(), mesh)),
            None => {
                tracing::warn!(
                    "identity {identity}: no ground truth `{expression}` in the neutral's topology; not shown"
                );
                return None;
            }
        }
    }
    Some(BlendshapeSet { identity: identity.to_string(), neutral, targets })
}

/// Writes the site (see the crate's docs) for the engine's `register` run.
pub fn write_site(engine: &Engine, options: &ViewOptions) -> Result<Site, ViewError> {
    let out = &options.out;
    let vocabulary = &engine.config().vocabulary;
    let config: RegisterConfig = engine.tree().section("register").map_err(|e| ViewError::Data(e.to_string()))?;
    let register = engine.read_output("register")?;
    let wanted = |id: &str| options.identities.as_ref().is_none_or(|ids| ids.iter().any(|i| i == id));
    let mut methods = Vec::new();
    let mut sets: BTreeMap<String, BTreeMap<String, BlendshapeSet>> = BTreeMap::new();
    let named = || config.methods.iter().map(Method::to_string).collect();
    for method in options.methods.clone().unwrap_or_else(named) {
        let found = blendshape_sets(&register, &method, vocabulary)?;
        let found: BTreeMap<String, BlendshapeSet> =
            found.into_iter().filter(|s| wanted(&s.identity)).map(|s| (s.identity.clone(), s)).collect();
        if found.is_empty() {
            tracing::warn!("method {method}: no corresponded blendshapes; not shown");
            continue;
        }
        methods.push(method.clone());
        sets.insert(method, found);
    }
    let identities: Vec<String> = {
        let mut all: Vec<String> = sets.values().flat_map(|s| s.keys().cloned()).collect();
        all.sort();
        all.dedup();
        all
    };
    if identities.is_empty() {
        return Err(ViewError::Data("no identity has corresponded blendshapes to show".to_string()));
    }
    let align = engine.read_output("align")?;
    let aligned = rhpipe_stages::align::AlignedMesh::read(&align).map_err(|e| ViewError::Data(e.to_string()))?;
    if let Some(root) = &config.ground_truth {
        let truths: BTreeMap<String, BlendshapeSet> = aligned
            .iter()
            .filter(|row| row.expression == vocabulary.neutral && identities.iter().any(|i| i == row.identity))
            .filter_map(|row| ground_truth(root, row.identity, row.transform, engine))
            .map(|s| (s.identity.clone(), s))
            .collect();
        if !truths.is_empty() {
            methods.push(GROUND_TRUTH.to_string());
            sets.insert(GROUND_TRUTH.to_string(), truths);
        }
    }
    let mut glbs = Vec::new();
    let mut write = |relative: String, write: &dyn Fn(&Path) -> Result<(), rhpipe_geometry::MeshError>| {
        let path = under(out, &relative)?;
        write(&path)?;
        glbs.push((relative, std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0)));
        Ok::<(), ViewError>(())
    };
    let mut entries: BTreeMap<String, serde_json::Value> =
        identities.iter().map(|id| (id.clone(), serde_json::json!({"id": id, "methods": {}, "targets": {}}))).collect();
    for (method, by_identity) in &sets {
        for (id, set) in by_identity {
            let relative = format!("glb/{method}/{id}.glb");
            write(relative.clone(), &|p| write_glb_with_targets(&set.neutral, &set.morph_targets(), p))?;
            if let Some(entry) = entries.get_mut(id) {
                entry["methods"][method] = relative.into();
            }
        }
    }
    for row in aligned.iter().filter(|r| identities.iter().any(|i| i == r.identity)) {
        let mesh = rhpipe_geometry::encode::decode(row.mesh)
            .map_err(|e| ViewError::Data(format!("identity {}, expression {}: {e}", row.identity, row.expression)))?;
        let relative = format!("targets/{}/{}.glb", row.identity, row.expression);
        write(relative.clone(), &|p| write_glb(&mesh, p))?;
        if let Some(entry) = entries.get_mut(row.identity) {
            entry["targets"][row.expression] = relative.into();
        }
    }
    let animations = copy_animations(options.animations.as_deref(), out)?;
    copy_three(&options.three, out)?;
    for (name, text) in PAGE {
        let path = under(out, name)?;
        rhpipe_engine::store::write_atomic(&path, text.as_bytes())?;
    }
    let manifest = serde_json::json!({
        "run": format!("register methods: {}", methods.join(", ")),
        "vocabulary": {
            "neutral": vocabulary.neutral,
            "targets": vocabulary.expressions.iter().filter(|e| **e != vocabulary.neutral).collect::<Vec<_>>(),
        },
        "methods": methods,
        "identities": entries.into_values().collect::<Vec<_>>(),
        "animations": animations,
    });
    let path = under(out, "manifest.json")?;
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| ViewError::Data(e.to_string()))?;
    rhpipe_engine::store::write_atomic(&path, text.as_bytes())?;
    Ok(Site { index: out.join("index.html"), methods, identities: identities.len(), glbs })
}

/// Copies the animated GLBs of `from` to `<out>/animations/`; their manifest entries.
fn copy_animations(from: Option<&Path>, out: &Path) -> Result<Vec<serde_json::Value>, ViewError> {
    let Some(from) = from else { return Ok(Vec::new()) };
    let mut files: Vec<PathBuf> = std::fs::read_dir(from)
        .map_err(io(from))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "glb"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(ViewError::Data(format!("animations={}: no .glb files there", from.display())));
    }
    let mut entries = Vec::new();
    for file in files {
        let name = file.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let relative = format!("animations/{name}.glb");
        let target = under(out, &relative)?;
        std::fs::copy(&file, &target).map_err(io(&file))?;
        entries.push(serde_json::json!({"name": name, "file": relative}));
    }
    Ok(entries)
}

fn copy_three(three: &Path, out: &Path) -> Result<(), ViewError> {
    if !three.join("build/three.module.js").is_file() {
        return Err(ViewError::NoThree(three.to_path_buf()));
    }
    for file in THREE_FILES {
        let from = three.join(file);
        let to = under(out, &format!("vendor/three/{file}"))?;
        std::fs::copy(&from, &to).map_err(io(&from))?;
    }
    Ok(())
}
