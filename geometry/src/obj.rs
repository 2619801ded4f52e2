//! Wavefront OBJ + MTL (what Hunyuan3D, trimesh, Blender and most research code write).
//!
//! The geometry is parsed here, not by `tobj`: a registration's predictions are corresponded
//! by *vertex order* (the neutral's `v` lines), and `tobj` renumbers vertices in the order
//! faces first use them (single-index mode), which silently breaks correspondence. Here a
//! vertex is its `v` line: index k is the k-th `v` of the file. Faces are fan-triangulated;
//! negative (relative) indices are resolved. `vn` is ignored (normals are recomputed). A
//! vertex is split only where the format forces it: when faces give one `v` several `vt`,
//! the first `vt` stays on the vertex and each other one gets a copy appended after the
//! file's vertices (a warning says how many; such a mesh keeps the file's order for every
//! unsplit vertex, but a prediction whose vertices were split has more vertices than the
//! neutral and is not corresponded). Materials come from `tobj::load_mtl` (`map_Kd` of the
//! face's `usemtl`, else the first textured material, is the texture).

use crate::mesh::{Mesh, MeshError, MeshReport, Texture};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

/// What the `f` lines say of one corner: its `v` and `vt` (0-based).
type Corner = (usize, Option<usize>);

struct Parsed {
    positions: Vec<[f32; 3]>,
    colors: Vec<[f32; 3]>,
    texcoords: Vec<[f32; 2]>,
    triangles: Vec<[Corner; 3]>,
    mtllib: Option<String>,
    material: Option<String>,
}

fn parse(path: &Path, text: &str) -> Result<Parsed, MeshError> {
    let error = |line: usize, message: String| MeshError::Read {
        path: path.to_path_buf(),
        message: format!("line {}: {message}", line + 1),
    };
    let mut parsed = Parsed {
        positions: Vec::new(),
        colors: Vec::new(),
        texcoords: Vec::new(),
        triangles: Vec::new(),
        mtllib: None,
        material: None,
    };
    let floats = |line: usize, fields: &[&str]| -> Result<Vec<f32>, MeshError> {
        fields.iter().map(|f| f.parse::<f32>().map_err(|_| error(line, format!("`{f}` is not a number")))).collect()
    };
    for (line, content) in text.lines().enumerate() {
        let fields: Vec<&str> = content.split('#').next().unwrap_or("").split_whitespace().collect();
        let Some((keyword, rest)) = fields.split_first() else { continue };
        match *keyword {
            "v" => {
                let v = floats(line, rest)?;
                if v.len() < 3 {
                    return Err(error(line, format!("a vertex needs 3 coordinates, found {}", v.len())));
                }
                if v[..3].iter().any(|c| !c.is_finite()) {
                    let location = format!("line {} (`v` {})", line + 1, parsed.positions.len() + 1);
                    return Err(MeshError::NonFinite {
                        path: path.to_path_buf(),
                        location,
                        position: [v[0], v[1], v[2]],
                    });
                }
                parsed.positions.push([v[0], v[1], v[2]]);
                if v.len() >= 6 {
                    parsed.colors.push([v[3], v[4], v[5]]);
                }
            }
            "vt" => {
                let t = floats(line, rest)?;
                parsed.texcoords.push([t.first().copied().unwrap_or(0.0), t.get(1).copied().unwrap_or(0.0)]);
            }
            "f" => {
                let corners = rest
                    .iter()
                    .map(|c| corner(c, parsed.positions.len(), parsed.texcoords.len()).map_err(|m| error(line, m)))
                    .collect::<Result<Vec<Corner>, _>>()?;
                if corners.len() < 3 {
                    return Err(error(line, format!("a face needs 3 vertices, found {}", corners.len())));
                }
                for k in 1..corners.len() - 1 {
                    parsed.triangles.push([corners[0], corners[k], corners[k + 1]]);
                }
            }
            "mtllib" if parsed.mtllib.is_none() => parsed.mtllib = Some(rest.join(" ")),
            "usemtl" if parsed.material.is_none() => parsed.material = Some(rest.join(" ")),
            _ => {}
        }
    }
    Ok(parsed)
}

/// One `f` token (`v`, `v/vt`, `v/vt/vn`, `v//vn`; 1-based or negative) as 0-based indices.
fn corner(token: &str, vertices: usize, texcoords: usize) -> Result<Corner, String> {
    let mut parts = token.split('/');
    let resolve = |field: &str, count: usize, what: &str| -> Result<usize, String> {
        let i: i64 = field.parse().map_err(|_| format!("`{token}`: `{field}` is not an index"))?;
        let resolved = if i < 0 { count as i64 + i } else { i - 1 };
        if resolved < 0 || resolved >= count as i64 {
            return Err(format!("face {what} index {i} is out of bounds (the file has {count} before this line)"));
        }
        Ok(resolved as usize)
    };
    let v = resolve(parts.next().unwrap_or(""), vertices, "vertex")?;
    let vt = match parts.next() {
        Some(t) if !t.is_empty() => Some(resolve(t, texcoords, "texture")?),
        _ => None,
    };
    Ok((v, vt))
}

pub fn read_obj(path: &Path) -> Result<(Mesh, MeshReport), MeshError> {
    let read_error = |message: String| MeshError::Read { path: path.to_path_buf(), message };
    let bytes = std::fs::read(path).map_err(|e| read_error(e.to_string()))?;
    let parsed = parse(path, &String::from_utf8_lossy(&bytes))?;
    let mut warnings = Vec::new();
    let n = parsed.positions.len();
    let mut positions = parsed.positions;
    let mut colors = (parsed.colors.len() == n).then_some(parsed.colors);
    // Every corner has a vt: uvs per vertex, splitting a vertex only for a second vt.
    let with_uvs = !parsed.triangles.is_empty() && parsed.triangles.iter().flatten().all(|(_, t)| t.is_some());
    let mut uv_of: Vec<Option<usize>> = vec![None; n];
    let mut copies: HashMap<Corner, u32> = HashMap::new();
    let mut uv_index: Vec<Option<usize>> = Vec::new();
    let mut triangles = Vec::with_capacity(parsed.triangles.len());
    for face in &parsed.triangles {
        triangles.push(face.map(|(v, t)| {
            if !with_uvs {
                return v as u32;
            }
            match uv_of[v] {
                None => {
                    uv_of[v] = t;
                    v as u32
                }
                Some(first) if Some(first) == t => v as u32,
                Some(_) => *copies.entry((v, t)).or_insert_with(|| {
                    positions.push(positions[v]);
                    if let Some(c) = colors.as_mut() {
                        c.push(c[v]);
                    }
                    uv_index.push(t);
                    (positions.len() - 1) as u32
                }),
            }
        }));
    }
    if !copies.is_empty() {
        warnings.push(format!(
            "{}: {} vertices split where faces give one `v` several `vt` (appended after the file's {n})",
            path.display(),
            copies.len()
        ));
    }
    // OBJ's v points up, glTF's (ours) down. Unreferenced vertices get uv (0, 0).
    let uvs = with_uvs.then(|| {
        uv_of
            .iter()
            .chain(&uv_index)
            .map(|t| t.map_or([0.0, 0.0], |t| [parsed.texcoords[t][0], 1.0 - parsed.texcoords[t][1]]))
            .collect()
    });
    if colors.as_ref().is_some_and(|c| c.len() != positions.len()) {
        colors = None;
    }
    let mut mesh = Mesh { positions, triangles, colors, uvs, ..Mesh::default() };
    let dir = path.parent().unwrap_or(Path::new("."));
    if let Some(library) = &parsed.mtllib {
        match tobj::load_mtl(dir.join(library)) {
            Ok((materials, names)) => {
                let chosen = parsed
                    .material
                    .as_ref()
                    .and_then(|m| names.get(m))
                    .and_then(|i| materials.get(*i))
                    .and_then(|m| m.diffuse_texture.clone());
                if let Some(file) = chosen.or_else(|| materials.iter().find_map(|m| m.diffuse_texture.clone())) {
                    let texture_path = dir.join(&file);
                    match crate::images::open(&texture_path) {
                        Ok(img) => {
                            let rgba = img.to_rgba8();
                            mesh.texture =
                                Some(Texture { width: rgba.width(), height: rgba.height(), rgba: rgba.into_raw() });
                        }
                        Err(e) if texture_path.exists() => warnings.push(format!(
                            "{}: texture {} unreadable ({e}); no texture",
                            path.display(),
                            texture_path.display()
                        )),
                        Err(_) => warnings.push(
                            MeshError::MissingTexture { path: path.to_path_buf(), texture: texture_path }.to_string(),
                        ),
                    }
                }
            }
            Err(e) => warnings.push(format!("{}: material library not loaded ({e}); no texture", path.display())),
        }
    }
    let labels_path = path.with_extension("labels");
    if labels_path.is_file() {
        let text =
            std::fs::read_to_string(&labels_path).map_err(|e| read_error(format!("{}: {e}", labels_path.display())))?;
        let labels: Result<Vec<u8>, _> = text.split_whitespace().map(str::parse::<u8>).collect();
        match labels {
            Ok(labels) if labels.len() == mesh.triangles.len() => mesh.face_labels = Some(labels),
            Ok(labels) => warnings.push(format!(
                "{}: {} labels for {} triangles; ignored",
                labels_path.display(),
                labels.len(),
                mesh.triangles.len()
            )),
            Err(e) => warnings.push(format!("{}: not a list of 0-255 labels ({e}); ignored", labels_path.display())),
        }
    }
    let (mesh, mut report) = mesh.validated(path)?;
    report.warnings.extend(warnings);
    Ok((mesh, report))
}

/// Per-face labels for the OBJ side-car: the face labels, or the majority of each face's
/// vertex labels (OBJ has no per-vertex attribute slot, and readers may reorder vertices,
/// but never faces).
fn face_labels(mesh: &Mesh) -> Option<Vec<u8>> {
    if let Some(labels) = &mesh.face_labels {
        return Some(labels.clone());
    }
    let vertex = mesh.vertex_labels.as_ref()?;
    Some(
        mesh.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|v| vertex[v as usize]);
                if b == c {
                    b
                } else {
                    a
                }
            })
            .collect(),
    )
}

/// Writes `path` (.obj), and when the mesh has a texture `<stem>.mtl` and `<stem>.png`.
/// Vertex colours go on the `v` lines (the common `v x y z r g b` extension); semantic
/// labels go to the side-car `<stem>.labels` (one label per face, in face order).
pub fn write_obj(mesh: &Mesh, path: &Path) -> Result<(), MeshError> {
    let write_error = |e: std::io::Error| MeshError::Write { path: path.to_path_buf(), message: e.to_string() };
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "mesh".into());
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(write_error)?);
    if let Some(texture) = &mesh.texture {
        writeln!(out, "mtllib {stem}.mtl").map_err(write_error)?;
        let png = dir.join(format!("{stem}.png"));
        image::save_buffer(&png, &texture.rgba, texture.width, texture.height, image::ColorType::Rgba8)
            .map_err(|e| MeshError::Write { path: png.clone(), message: e.to_string() })?;
        std::fs::write(dir.join(format!("{stem}.mtl")), format!("newmtl material0\nKd 1 1 1\nmap_Kd {stem}.png\n"))
            .map_err(write_error)?;
    }
    for (i, p) in mesh.positions.iter().enumerate() {
        match &mesh.colors {
            Some(c) => writeln!(out, "v {} {} {} {} {} {}", p[0], p[1], p[2], c[i][0], c[i][1], c[i][2]),
            None => writeln!(out, "v {} {} {}", p[0], p[1], p[2]),
        }
        .map_err(write_error)?;
    }
    if let Some(uvs) = &mesh.uvs {
        for uv in uvs {
            writeln!(out, "vt {} {}", uv[0], 1.0 - uv[1]).map_err(write_error)?;
        }
    }
    if mesh.texture.is_some() {
        writeln!(out, "usemtl material0").map_err(write_error)?;
    }
    if let Some(labels) = face_labels(mesh) {
        let text: Vec<String> = labels.iter().map(u8::to_string).collect();
        std::fs::write(path.with_extension("labels"), text.join("\n") + "\n").map_err(write_error)?;
    }
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i + 1);
        if mesh.uvs.is_some() { writeln!(out, "f {a}/{a} {b}/{b} {c}/{c}") } else { writeln!(out, "f {a} {b} {c}") }
            .map_err(write_error)?;
    }
    out.flush().map_err(write_error)
}
