//! Geometry shared by the stages and the renderer: the [`Mesh`] type, its readers and
//! writers (OBJ + MTL, glTF 2.0 / GLB), validation, pinhole [`Camera`]s with the
//! protocol's view sets, and rigid/similarity transforms.
//!
//! It is its own crate because three consumers need the same types — the import and
//! alignment stages, the Embree renderer (`eval/render`), and later voxelization,
//! registration and evaluation — and none of them should depend on another's code.

pub mod camera;
pub mod encode;
pub mod gltf_io;
pub mod images;
pub mod kdtree;
pub mod mesh;
pub mod obj;
pub mod rng;
pub mod shapes;
pub mod transform;
pub mod voxel;

pub use camera::{Camera, ViewSet};
pub use mesh::{Mesh, MeshError, MeshReport, Texture};
pub use transform::Similarity;

pub type Vec3 = [f32; 3];

/// Reads a mesh by extension: `.obj`, `.gltf`, `.glb`.
pub fn read_mesh(path: &std::path::Path) -> Result<(Mesh, MeshReport), MeshError> {
    match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("obj") => obj::read_obj(path),
        Some("gltf") | Some("glb") => gltf_io::read_gltf(path),
        _ => Err(MeshError::UnsupportedFormat { path: path.to_path_buf() }),
    }
}
