//! GLB writing: the mesh's attributes, morph targets (sparse where mostly zero) and one
//! weights + rotation animation, in one binary chunk.

use crate::mesh::{Mesh, MeshError};
use std::path::Path;

/// Writes a GLB: POSITION, NORMAL, TEXCOORD_0, COLOR_0 and `_LABEL` when present, u32
/// indices, and the texture as an embedded PNG.
pub fn write_glb(mesh: &Mesh, path: &Path) -> Result<(), MeshError> {
    write_glb_with_targets(mesh, &[], path)
}

/// A blendshape of a mesh: the same vertices at other positions, with their normals.
pub struct MorphTarget {
    pub name: String,
    pub positions: Vec<crate::Vec3>,
    pub normals: Vec<crate::Vec3>,
}

/// Deltas at most this long are written as zero (sparse accessors hold the others).
pub const MORPH_DELTA_EPSILON: f32 = 1e-6;

/// The glTF 2.0 enum values rhpipe writes (the spec's `target`, `componentType`, sampler
/// filter and primitive `mode` codes, which are OpenGL's).
mod gl {
    pub const ARRAY_BUFFER: u32 = 34962;
    pub const ELEMENT_ARRAY_BUFFER: u32 = 34963;
    pub const UNSIGNED_BYTE: u32 = 5121;
    pub const UNSIGNED_INT: u32 = 5125;
    pub const FLOAT: u32 = 5126;
    pub const LINEAR: u32 = 9729;
    pub const TRIANGLES: u32 = 4;
}

/// The binary chunk of a GLB being written, with its buffer views and accessors.
#[derive(Default)]
struct GlbBuffers {
    bin: Vec<u8>,
    views: Vec<serde_json::Value>,
    accessors: Vec<serde_json::Value>,
}

impl GlbBuffers {
    /// Appends `bytes` (4-byte aligned) as a buffer view; its index.
    fn view(&mut self, bytes: &[u8], target: Option<u32>, stride: Option<u32>) -> usize {
        self.pad();
        let mut view = serde_json::json!({"buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()});
        if let Some(t) = target {
            view["target"] = t.into();
        }
        if let Some(stride) = stride {
            view["byteStride"] = stride.into();
        }
        self.bin.extend_from_slice(bytes);
        self.views.push(view);
        self.views.len() - 1
    }

    fn accessor(&mut self, accessor: serde_json::Value) -> usize {
        self.accessors.push(accessor);
        self.accessors.len() - 1
    }

    /// A float vertex attribute (`VEC2` / `VEC3`) in its own view; its accessor's index.
    fn float_attribute(&mut self, values: &mut dyn Iterator<Item = f32>, count: usize, kind: &str) -> usize {
        let view = self.view(&f32_bytes(values), Some(gl::ARRAY_BUFFER), None);
        self.accessor(serde_json::json!({"bufferView": view, "componentType": gl::FLOAT, "count": count, "type": kind}))
    }

    fn pad(&mut self) {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
    }
}

fn f32_bytes(values: &mut dyn Iterator<Item = f32>) -> Vec<u8> {
    values.flat_map(f32::to_le_bytes).collect()
}

/// The accessors of one vertex attribute's morph deltas (`base` to `moved`): none stored when
/// all are zero, sparse when most are, dense otherwise.
fn morph_deltas(buffers: &mut GlbBuffers, base: &[crate::Vec3], moved: &[crate::Vec3]) -> usize {
    let n = base.len();
    let deltas: Vec<[f32; 3]> = base
        .iter()
        .zip(moved)
        .map(|(a, b)| [b[0] - a[0], b[1] - a[1], b[2] - a[2]])
        .map(|d| if d.iter().all(|c| c.abs() <= MORPH_DELTA_EPSILON) { [0.0; 3] } else { d })
        .collect();
    let nonzero: Vec<u32> = (0..n as u32).filter(|&i| deltas[i as usize] != [0.0; 3]).collect();
    let (mut lo, mut hi) = ([0.0f32; 3], [0.0f32; 3]);
    for d in &deltas {
        for k in 0..3 {
            lo[k] = lo[k].min(d[k]);
            hi[k] = hi[k].max(d[k]);
        }
    }
    let mut accessor =
        serde_json::json!({"componentType": gl::FLOAT, "count": n, "type": "VEC3", "min": lo, "max": hi});
    if nonzero.is_empty() {
        // No bufferView and no sparse: all zeros.
    } else if nonzero.len() * 2 < n {
        let index_bytes: Vec<u8> = nonzero.iter().flat_map(|i| i.to_le_bytes()).collect();
        let iv = buffers.view(&index_bytes, None, None);
        let vv = buffers.view(&f32_bytes(&mut nonzero.iter().flat_map(|&i| deltas[i as usize])), None, None);
        accessor["sparse"] = serde_json::json!({"count": nonzero.len(), "indices": {"bufferView": iv, "componentType": gl::UNSIGNED_INT}, "values": {"bufferView": vv}});
    } else {
        accessor["bufferView"] =
            buffers.view(&f32_bytes(&mut deltas.iter().flatten().copied()), Some(gl::ARRAY_BUFFER), None).into();
    }
    buffers.accessor(accessor)
}

/// The primitive of `mesh`: its vertex attributes and indices.
fn primitive(buffers: &mut GlbBuffers, mesh: &Mesh) -> serde_json::Value {
    let n = mesh.positions.len();
    let (lo, hi) = mesh.bounds();
    let mut attributes = serde_json::Map::new();
    let v = buffers.view(&f32_bytes(&mut mesh.positions.iter().flatten().copied()), Some(gl::ARRAY_BUFFER), None);
    let position = buffers.accessor(serde_json::json!({"bufferView": v, "componentType": gl::FLOAT, "count": n, "type": "VEC3", "min": lo, "max": hi}));
    attributes.insert("POSITION".into(), position.into());
    attributes.insert(
        "NORMAL".into(),
        buffers.float_attribute(&mut mesh.normals.iter().flatten().copied(), n, "VEC3").into(),
    );
    if let Some(uvs) = &mesh.uvs {
        attributes
            .insert("TEXCOORD_0".into(), buffers.float_attribute(&mut uvs.iter().flatten().copied(), n, "VEC2").into());
    }
    if let Some(colors) = &mesh.colors {
        attributes
            .insert("COLOR_0".into(), buffers.float_attribute(&mut colors.iter().flatten().copied(), n, "VEC3").into());
    }
    if let Some(labels) = &mesh.vertex_labels {
        // Vertex attributes must be 4-byte aligned per element: one byte, three of padding.
        let padded: Vec<u8> = labels.iter().flat_map(|&l| [l, 0, 0, 0]).collect();
        let v = buffers.view(&padded, Some(gl::ARRAY_BUFFER), Some(4));
        let labels = buffers.accessor(
            serde_json::json!({"bufferView": v, "componentType": gl::UNSIGNED_BYTE, "count": n, "type": "SCALAR"}),
        );
        attributes.insert("_LABEL".into(), labels.into());
    }
    let index_bytes: Vec<u8> = mesh.triangles.iter().flatten().flat_map(|i| i.to_le_bytes()).collect();
    let v = buffers.view(&index_bytes, Some(gl::ELEMENT_ARRAY_BUFFER), None);
    let indices = buffers.accessor(serde_json::json!({"bufferView": v, "componentType": gl::UNSIGNED_INT, "count": mesh.triangles.len() * 3, "type": "SCALAR"}));
    serde_json::json!({"attributes": attributes, "indices": indices, "mode": gl::TRIANGLES})
}

/// The 12-byte header, the JSON chunk (space-padded) and the BIN chunk of a GLB.
fn glb_container(root: &serde_json::Value, bin: &[u8]) -> Result<Vec<u8>, serde_json::Error> {
    let mut json = serde_json::to_vec(root)?;
    while json.len() % 4 != 0 {
        json.push(b' ');
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut glb = Vec::with_capacity(total);
    glb.extend_from_slice(b"glTF");
    glb.extend_from_slice(&2u32.to_le_bytes());
    glb.extend_from_slice(&(total as u32).to_le_bytes());
    glb.extend_from_slice(&(json.len() as u32).to_le_bytes());
    glb.extend_from_slice(b"JSON");
    glb.extend_from_slice(&json);
    glb.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    glb.extend_from_slice(b"BIN\0");
    glb.extend_from_slice(bin);
    Ok(glb)
}

/// [`write_glb`] with morph targets: POSITION and NORMAL deltas against the base mesh,
/// default weights 0, names in `mesh.extras.targetNames` (three.js, Blender, Babylon) and
/// again in the node's `extras` (some converters drop the mesh's). A target whose deltas
/// are mostly zero (a localized expression) is written as a sparse accessor; an all-zero
/// one as an accessor with no data (zeros by the spec).
pub fn write_glb_with_targets(mesh: &Mesh, targets: &[MorphTarget], path: &Path) -> Result<(), MeshError> {
    write_glb_document(mesh, targets, None, path)
}

/// A performance of a mesh's morph targets: per frame the targets' weights and, optionally,
/// the rotation of the whole head about a pivot (the neck).
pub struct WeightsAnimation {
    /// Seconds, strictly increasing.
    pub times: Vec<f32>,
    /// One row per frame, one weight per morph target.
    pub weights: Vec<Vec<f32>>,
    /// Unit quaternions `[x, y, z, w]` (glTF's order), one per frame.
    pub rotations: Option<Vec<[f32; 4]>>,
    /// The point the head turns about, in the mesh's coordinates.
    pub pivot: crate::Vec3,
}

/// [`write_glb_with_targets`] plus one animation: a `weights` channel on the mesh's node and
/// a `rotation` channel on its parent, a node at the pivot (the mesh node is translated by
/// minus the pivot, so at rotation identity the mesh is where it was). Linear interpolation:
/// three.js's AnimationMixer, Blender and the validator read both channels.
pub fn write_animated_glb(
    mesh: &Mesh,
    targets: &[MorphTarget],
    animation: &WeightsAnimation,
    path: &Path,
) -> Result<(), MeshError> {
    let bad = |message: String| MeshError::Write { path: path.to_path_buf(), message };
    let frames = animation.times.len();
    if frames == 0 || animation.times.windows(2).any(|w| w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater)) {
        return Err(bad("an animation needs one or more frames at strictly increasing times".to_string()));
    }
    if let Some(row) = animation.weights.iter().position(|w| w.len() != targets.len()) {
        return Err(bad(format!(
            "frame {row} has {} weights for {} targets",
            animation.weights[row].len(),
            targets.len()
        )));
    }
    if animation.weights.len() != frames || animation.rotations.as_ref().is_some_and(|r| r.len() != frames) {
        return Err(bad(format!("{frames} times but a channel with another number of frames")));
    }
    write_glb_document(mesh, targets, Some(animation), path)
}

/// The input and output accessors of the animation's samplers, and the animation object.
fn animation_json(buffers: &mut GlbBuffers, animation: &WeightsAnimation) -> serde_json::Value {
    let frames = animation.times.len();
    let times = buffers.view(&f32_bytes(&mut animation.times.iter().copied()), None, None);
    let (first, last) = (animation.times[0], animation.times[frames - 1]);
    let input = buffers.accessor(serde_json::json!({"bufferView": times, "componentType": gl::FLOAT, "count": frames, "type": "SCALAR", "min": [first], "max": [last]}));
    let values: Vec<f32> = animation.weights.iter().flatten().copied().collect();
    let view = buffers.view(&f32_bytes(&mut values.iter().copied()), None, None);
    let weights = buffers.accessor(
        serde_json::json!({"bufferView": view, "componentType": gl::FLOAT, "count": values.len(), "type": "SCALAR"}),
    );
    let mut samplers = vec![serde_json::json!({"input": input, "output": weights, "interpolation": "LINEAR"})];
    let mut channels = vec![serde_json::json!({"sampler": 0, "target": {"node": 1, "path": "weights"}})];
    if let Some(rotations) = &animation.rotations {
        let view = buffers.view(&f32_bytes(&mut rotations.iter().flatten().copied()), None, None);
        let output = buffers.accessor(
            serde_json::json!({"bufferView": view, "componentType": gl::FLOAT, "count": frames, "type": "VEC4"}),
        );
        samplers.push(serde_json::json!({"input": input, "output": output, "interpolation": "LINEAR"}));
        channels.push(serde_json::json!({"sampler": 1, "target": {"node": 0, "path": "rotation"}}));
    }
    serde_json::json!({"name": "retargeted", "samplers": samplers, "channels": channels})
}

fn write_glb_document(
    mesh: &Mesh,
    targets: &[MorphTarget],
    animation: Option<&WeightsAnimation>,
    path: &Path,
) -> Result<(), MeshError> {
    let write_error = |message: String| MeshError::Write { path: path.to_path_buf(), message };
    let mut buffers = GlbBuffers::default();
    let mut primitive = primitive(&mut buffers, mesh);
    let morphs: Vec<serde_json::Value> = targets
        .iter()
        .map(|target| {
            let position = morph_deltas(&mut buffers, &mesh.positions, &target.positions);
            let normal = morph_deltas(&mut buffers, &mesh.normals, &target.normals);
            serde_json::json!({"POSITION": position, "NORMAL": normal})
        })
        .collect();
    let names: Vec<&str> = targets.iter().map(|t| t.name.as_str()).collect();
    if !targets.is_empty() {
        primitive["targets"] = morphs.into();
    }
    let mut root = serde_json::json!({
        "asset": {"version": "2.0", "generator": "rhpipe"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
    });
    if let Some(texture) = &mesh.texture {
        let mut png = Vec::new();
        image::write_buffer_with_format(
            &mut std::io::Cursor::new(&mut png),
            &texture.rgba,
            texture.width,
            texture.height,
            image::ColorType::Rgba8,
            image::ImageFormat::Png,
        )
        .map_err(|e| write_error(e.to_string()))?;
        let v = buffers.view(&png, None, None);
        root["images"] = serde_json::json!([{"bufferView": v, "mimeType": "image/png"}]);
        root["samplers"] = serde_json::json!([{"magFilter": gl::LINEAR, "minFilter": gl::LINEAR}]);
        root["textures"] = serde_json::json!([{"source": 0, "sampler": 0}]);
        root["materials"] =
            serde_json::json!([{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0}}]);
        primitive["material"] = 0.into();
    } else {
        // Without a material glTF's default is metallic (metallicFactor 1), which three.js and
        // Blender draw nearly black without an environment map: a head is not metal.
        root["materials"] = serde_json::json!([{"pbrMetallicRoughness": {"metallicFactor": 0.0}}]);
        primitive["material"] = 0.into();
    }
    if let Some(animation) = animation {
        let p = animation.pivot;
        root["nodes"] = serde_json::json!([
            {"name": "head", "translation": p, "children": [1]},
            {"name": "face", "mesh": 0, "translation": [-p[0], -p[1], -p[2]]},
        ]);
        root["animations"] = serde_json::json!([animation_json(&mut buffers, animation)]);
    }
    let mesh_node = if animation.is_some() { 1 } else { 0 };
    buffers.pad();
    root["meshes"] = if targets.is_empty() {
        serde_json::json!([{"primitives": [primitive]}])
    } else {
        root["nodes"][mesh_node]["extras"] = serde_json::json!({"targetNames": names});
        serde_json::json!([{"primitives": [primitive], "weights": vec![0.0; targets.len()], "extras": {"targetNames": names}}])
    };
    root["bufferViews"] = std::mem::take(&mut buffers.views).into();
    root["accessors"] = std::mem::take(&mut buffers.accessors).into();
    root["buffers"] = serde_json::json!([{"byteLength": buffers.bin.len()}]);
    let glb = glb_container(&root, &buffers.bin).map_err(|e| write_error(e.to_string()))?;
    std::fs::write(path, glb).map_err(|e| write_error(e.to_string()))
}
