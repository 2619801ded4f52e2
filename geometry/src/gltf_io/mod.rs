//! glTF 2.0 / GLB (what TRELLIS and Hunyuan3D write): every triangle primitive of the
//! default scene with its node transforms applied, `TEXCOORD_0` + the base-colour texture,
//! `COLOR_0`, and rhpipe's per-vertex semantic labels in the custom attribute `_LABEL`
//! (unsigned byte). Embedded and external buffers and images (via `gltf::import`).
//! Writing (GLB with morph targets and animations) is [`write`]'s.

use crate::mesh::{Mesh, MeshError, MeshReport, Texture};
use std::path::Path;

mod write;
pub use write::*;

type Mat4 = [[f32; 4]; 4];

fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    // Column-major, as glTF stores them: m[column][row].
    let mut out = [[0.0f32; 4]; 4];
    for c in 0..4 {
        for r in 0..4 {
            out[c][r] = (0..4).map(|k| a[k][r] * b[c][k]).sum();
        }
    }
    out
}

fn transform_point(m: &Mat4, p: [f32; 3]) -> [f32; 3] {
    let mut out = [0.0; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = m[0][r] * p[0] + m[1][r] * p[1] + m[2][r] * p[2] + m[3][r];
    }
    out
}

fn determinant3(m: &Mat4) -> f32 {
    m[0][0] * (m[1][1] * m[2][2] - m[2][1] * m[1][2]) - m[1][0] * (m[0][1] * m[2][2] - m[2][1] * m[0][2])
        + m[2][0] * (m[0][1] * m[1][2] - m[1][1] * m[0][2])
}

/// The base-colour image `source` of the document, decoded within `crate::images`' limits
/// (only the image the mesh uses: the gltf crate's import decodes every image, unbounded).
fn texture(
    document: &gltf::Document,
    buffers: &[gltf::buffer::Data],
    path: &Path,
    source: usize,
) -> Result<Texture, String> {
    let image = document.images().nth(source).ok_or_else(|| format!("no image {source}"))?;
    let bytes: std::borrow::Cow<[u8]> = match image.source() {
        gltf::image::Source::View { view, .. } => {
            let buffer = buffers.get(view.buffer().index()).ok_or("its buffer view's buffer is missing")?;
            buffer
                .0
                .get(view.offset()..view.offset() + view.length())
                .ok_or("its buffer view is outside its buffer")?
                .into()
        }
        gltf::image::Source::Uri { uri, .. } => match uri.strip_prefix("data:") {
            Some(data) => {
                let encoded = data.split_once(";base64,").map_or(data, |(_, b)| b);
                base64::decode(encoded).map_err(|e| format!("its data URI: {e}"))?.into()
            }
            None => {
                let relative = urlencoding::decode(uri).map_err(|e| format!("its URI {uri:?}: {e}"))?;
                let file = path.parent().unwrap_or(Path::new(".")).join(&*relative);
                std::fs::read(&file).map_err(|e| format!("{}: {e}", file.display()))?.into()
            }
        },
    };
    let rgba = crate::images::decode(&bytes).map_err(|e| e.to_string())?.to_rgba8();
    Ok(Texture { width: rgba.width(), height: rgba.height(), rgba: rgba.into_raw() })
}

/// Says what a file is when it is not what its extension claims: the gltf crate reads any
/// file without the `glTF` magic as JSON, so random bytes in a `.glb` would otherwise be
/// reported as "expected value at line 1 column 1".
fn check_container(path: &Path) -> Result<(), MeshError> {
    let read = |message: String| MeshError::Read { path: path.to_path_buf(), message };
    let mut head = [0u8; 64];
    let mut file = std::fs::File::open(path).map_err(|e| read(e.to_string()))?;
    let got = std::io::Read::read(&mut file, &mut head).map_err(|e| read(e.to_string()))?;
    let is_glb = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("glb"));
    if is_glb && (got < 12 || &head[..4] != b"glTF") {
        return Err(read(format!(
            "not a GLB file: it does not start with the `glTF` magic (first bytes {:02x?})",
            &head[..got.min(8)]
        )));
    }
    let text = head[..got].strip_prefix(b"\xEF\xBB\xBF").unwrap_or(&head[..got]);
    if !is_glb && !text.starts_with(b"glTF") && text.iter().find(|b| !b.is_ascii_whitespace()) != Some(&b'{') {
        return Err(read(
            "not a glTF JSON file: it does not start with `{` (nor with the GLB `glTF` magic)".to_string(),
        ));
    }
    Ok(())
}

/// The document and buffers of a glTF / GLB file (its images are decoded when used:
/// `texture`), every failure a [`MeshError`].
fn import(path: &Path) -> Result<(gltf::Document, Vec<gltf::buffer::Data>), MeshError> {
    check_container(path)?;
    let base = path.parent().unwrap_or(Path::new("."));
    // gltf-json 1.4 indexes accessors unchecked while validating (a POSITION attribute naming
    // an accessor that does not exist panics): a malformed file must be an error, not a crash.
    let read = || -> Result<_, gltf::Error> {
        let file = std::fs::File::open(path).map_err(gltf::Error::Io)?;
        let gltf::Gltf { document, blob } = gltf::Gltf::from_reader(std::io::BufReader::new(file))?;
        let buffers = gltf::import_buffers(&document, Some(base), blob)?;
        Ok((document, buffers))
    };
    let imported = std::panic::catch_unwind(read).map_err(|_| MeshError::Read {
        path: path.to_path_buf(),
        message:
            "malformed glTF: an attribute or index refers to an accessor, buffer view or buffer that does not exist"
                .to_string(),
    })?;
    imported.map_err(|e| match e {
        gltf::Error::Io(io) if io.kind() == std::io::ErrorKind::NotFound && path.exists() => {
            MeshError::Read { path: path.to_path_buf(), message: format!("a buffer it refers to is missing ({io})") }
        }
        other => MeshError::Read { path: path.to_path_buf(), message: other.to_string() },
    })
}

/// The primitive's `_LABEL` (or `LABEL`) attribute: one unsigned byte per vertex.
fn vertex_labels(
    primitive: &gltf::Primitive,
    buffers: &[gltf::buffer::Data],
    path: &Path,
    warnings: &mut Vec<String>,
) -> Option<Vec<u8>> {
    let accessor = primitive.attributes().find_map(|(semantic, accessor)| match semantic {
        gltf::Semantic::Extras(name) if name.trim_start_matches('_') == "LABEL" => Some(accessor),
        _ => None,
    })?;
    if accessor.data_type() != gltf::accessor::DataType::U8 {
        warnings.push(format!("{}: _LABEL must be unsigned bytes; ignored", path.display()));
        return None;
    }
    gltf::accessor::Iter::<u8>::new(accessor, |b: gltf::Buffer| buffers.get(b.index()).map(|d| &d.0[..]))
        .map(|it| it.collect())
}

pub fn read_gltf(path: &Path) -> Result<(Mesh, MeshReport), MeshError> {
    let (document, buffers) = import(path)?;
    let mut warnings = Vec::new();
    let mut mesh = Mesh::default();
    let scene = document.default_scene().or_else(|| document.scenes().next());
    let Some(scene) = scene else {
        return Err(MeshError::Empty { path: path.to_path_buf(), vertices: 0, triangles: 0 });
    };
    let identity: Mat4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let mut stack: Vec<(gltf::Node, Mat4)> = scene.nodes().map(|n| (n, identity)).collect();
    let mut texture_source: Option<usize> = None;
    while let Some((node, parent)) = stack.pop() {
        let world = mul(&parent, &node.transform().matrix());
        stack.extend(node.children().map(|c| (c, world)));
        let Some(gmesh) = node.mesh() else { continue };
        for primitive in gmesh.primitives() {
            if primitive.mode() != gltf::mesh::Mode::Triangles {
                warnings.push(format!(
                    "{}: skipped a {:?} primitive of mesh {}",
                    path.display(),
                    primitive.mode(),
                    gmesh.index()
                ));
                continue;
            }
            let reader = primitive.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
            let Some(positions) = reader.read_positions() else { continue };
            let positions: Vec<[f32; 3]> = positions.collect();
            if let Some((i, p)) = positions.iter().enumerate().find(|(_, p)| p.iter().any(|c| !c.is_finite())) {
                let location = format!("mesh {} primitive {}, POSITION element {i}", gmesh.index(), primitive.index());
                return Err(MeshError::NonFinite { path: path.to_path_buf(), location, position: *p });
            }
            let positions: Vec<[f32; 3]> = positions.into_iter().map(|p| transform_point(&world, p)).collect();
            let n = positions.len() as u32;
            let mut triangles: Vec<[u32; 3]> = match reader.read_indices() {
                Some(indices) => {
                    indices.into_u32().collect::<Vec<_>>().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
                }
                None => (0..n / 3).map(|i| [3 * i, 3 * i + 1, 3 * i + 2]).collect(),
            };
            if determinant3(&world) < 0.0 {
                // A mirroring transform flips the winding; keep the faces pointing outwards.
                triangles.iter_mut().for_each(|t| t.swap(1, 2));
            }
            let vertex_labels = vertex_labels(&primitive, &buffers, path, &mut warnings);
            if let Some(source) =
                primitive.material().pbr_metallic_roughness().base_color_texture().map(|t| t.texture().source().index())
            {
                match texture_source {
                    None => texture_source = Some(source),
                    Some(s) if s != source => warnings
                        .push(format!("{}: more than one base-colour texture; only image {s} is used", path.display())),
                    _ => {}
                }
            }
            mesh.append(Mesh {
                positions,
                triangles,
                uvs: reader.read_tex_coords(0).map(|t| t.into_f32().collect()),
                colors: reader.read_colors(0).map(|c| c.into_rgb_f32().collect()),
                vertex_labels,
                ..Mesh::default()
            });
        }
    }
    if let Some(source) = texture_source {
        match texture(&document, &buffers, path, source) {
            Ok(texture) => mesh.texture = Some(texture),
            Err(e) => {
                warnings.push(format!("{}: base-colour image {source} unreadable ({e}); no texture", path.display()))
            }
        }
    }
    let (mesh, mut report) = mesh.validated(path)?;
    report.warnings.extend(warnings);
    Ok((mesh, report))
}

/// A rig read from a glTF / GLB: the first triangle mesh of the default scene (node transforms
/// not applied: morph targets live in the mesh's own frame) with its morph targets, named by
/// `mesh.extras.targetNames` (three.js, Blender) — what ARKit-named face rigs carry.
pub struct MorphRig {
    pub base: Mesh,
    /// `(name, POSITION delta per vertex)`, in the file's target order; sparse and
    /// buffer-less (all-zero) accessors read as the spec says.
    pub targets: Vec<(String, Vec<crate::Vec3>)>,
}

/// Reads a [`MorphRig`]: an error when the file has no triangle mesh, a target has no
/// POSITION delta, or the targets are unnamed.
pub fn read_morph_rig(path: &Path) -> Result<MorphRig, MeshError> {
    let (document, buffers) = import(path)?;
    let read = |message: String| MeshError::Read { path: path.to_path_buf(), message };
    let gmesh = document.meshes().next().ok_or_else(|| read("no mesh".to_string()))?;
    let primitive = gmesh
        .primitives()
        .find(|p| p.mode() == gltf::mesh::Mode::Triangles)
        .ok_or_else(|| read("its first mesh has no triangle primitive".to_string()))?;
    let names: Vec<String> = gmesh
        .extras()
        .as_ref()
        .and_then(|raw| serde_json::from_str::<serde_json::Value>(raw.get()).ok())
        .and_then(|extras| serde_json::from_value(extras["targetNames"].clone()).ok())
        .ok_or_else(|| read("its first mesh names no morph targets (`extras.targetNames`)".to_string()))?;
    let reader = primitive.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
    let positions: Vec<crate::Vec3> =
        reader.read_positions().ok_or_else(|| read("its first primitive has no POSITION".to_string()))?.collect();
    let triangles = match reader.read_indices() {
        Some(indices) => indices.into_u32().collect::<Vec<_>>().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        None => (0..positions.len() as u32 / 3).map(|i| [3 * i, 3 * i + 1, 3 * i + 2]).collect(),
    };
    let mut targets = Vec::new();
    for (i, morph) in reader.read_morph_targets().enumerate() {
        let name = names.get(i).cloned().ok_or_else(|| read(format!("morph target {i} has no name")))?;
        let deltas: Vec<crate::Vec3> = match morph.0 {
            Some(deltas) => deltas.collect(),
            None => return Err(read(format!("morph target {i} (`{name}`) has no POSITION delta"))),
        };
        if deltas.len() != positions.len() {
            return Err(read(format!(
                "morph target `{name}` has {} deltas for {} vertices",
                deltas.len(),
                positions.len()
            )));
        }
        targets.push((name, deltas));
    }
    if targets.len() != names.len() {
        return Err(read(format!("{} target names for {} morph targets", names.len(), targets.len())));
    }
    let (base, _) = Mesh { positions, triangles, ..Mesh::default() }.validated(path)?;
    Ok(MorphRig { base, targets })
}
