//! Wavefront OBJ + MTL (what Hunyuan3D and many tools write): read with `tobj`
//! (triangulated, every object merged into one mesh, `map_Kd` as the texture), written
//! with the texture as a PNG beside the MTL.

use crate::mesh::{Mesh, MeshError, MeshReport, Texture};
use std::io::Write;
use std::path::Path;

pub fn read_obj(path: &Path) -> Result<(Mesh, MeshReport), MeshError> {
    let read_error = |message: String| MeshError::Read { path: path.to_path_buf(), message };
    let options = tobj::LoadOptions { triangulate: true, single_index: true, ignore_points: true, ignore_lines: true };
    let (models, materials) = tobj::load_obj(path, &options).map_err(|e| read_error(e.to_string()))?;
    let mut warnings = Vec::new();
    let materials = materials.unwrap_or_else(|e| {
        warnings.push(format!("{}: material library not loaded ({e}); no texture", path.display()));
        Vec::new()
    });
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut mesh = Mesh::default();
    let mut texture_file = None;
    for model in models {
        let m = model.mesh;
        let n = m.positions.len() / 3;
        let part = Mesh {
            positions: m.positions.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            triangles: m.indices.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            colors: (m.vertex_color.len() == n * 3 && n > 0).then(|| m.vertex_color.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()),
            // OBJ's v points up, glTF's (ours) down.
            uvs: (m.texcoords.len() == n * 2 && n > 0).then(|| m.texcoords.chunks_exact(2).map(|c| [c[0], 1.0 - c[1]]).collect()),
            ..Mesh::default()
        };
        if texture_file.is_none() {
            texture_file = m.material_id.and_then(|id| materials.get(id)).and_then(|mat| mat.diffuse_texture.clone());
        }
        mesh.append(part);
    }
    if let Some(file) = texture_file {
        let texture_path = dir.join(&file);
        match image::open(&texture_path) {
            Ok(img) => {
                let rgba = img.to_rgba8();
                mesh.texture = Some(Texture { width: rgba.width(), height: rgba.height(), rgba: rgba.into_raw() });
            }
            Err(e) if texture_path.exists() => warnings.push(format!("{}: texture {} unreadable ({e}); no texture", path.display(), texture_path.display())),
            Err(_) => warnings.push(MeshError::MissingTexture { path: path.to_path_buf(), texture: texture_path }.to_string()),
        }
    }
    let labels_path = path.with_extension("labels");
    if labels_path.is_file() {
        let text = std::fs::read_to_string(&labels_path).map_err(|e| read_error(format!("{}: {e}", labels_path.display())))?;
        let labels: Result<Vec<u8>, _> = text.split_whitespace().map(str::parse::<u8>).collect();
        match labels {
            Ok(labels) if labels.len() == mesh.triangles.len() => mesh.face_labels = Some(labels),
            Ok(labels) => warnings.push(format!("{}: {} labels for {} triangles; ignored", labels_path.display(), labels.len(), mesh.triangles.len())),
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
                if b == c { b } else { a }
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
        std::fs::write(dir.join(format!("{stem}.mtl")), format!("newmtl material0\nKd 1 1 1\nmap_Kd {stem}.png\n")).map_err(write_error)?;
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
        if mesh.uvs.is_some() {
            writeln!(out, "f {a}/{a} {b}/{b} {c}/{c}")
        } else {
            writeln!(out, "f {a} {b} {c}")
        }
        .map_err(write_error)?;
    }
    out.flush().map_err(write_error)
}
