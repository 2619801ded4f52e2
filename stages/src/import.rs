//! Stage `import`: the reconstructed mesh of every ingested (identity, expression), read
//! once from OBJ / glTF / GLB, validated, described, and stored in canonical binary form
//! (`rhpipe_geometry::encode`) so no later stage re-parses a file.
//!
//! Mesh files are found at `<import.root>/<import.pattern>.<ext>` with `{identity}` and
//! `{expression}` substituted, trying `import.extensions` in order.
//!
//! Output schema (one row per accepted identity x expression):
//!
//! | column | type | meaning |
//! |---|---|---|
//! | identity, expression | utf8 | the item |
//! | source | utf8 | the mesh file read |
//! | sha256 | utf8 | SHA-256 of that file |
//! | adapter | utf8 | the source adapter and the transform it applied |
//! | vertices, triangles | uint32 | counts after validation |
//! | degenerate_dropped | uint32 | degenerate triangles removed |
//! | non_manifold_edges, boundary_edges, holes, components | uint32 | topology |
//! | bbox_min_x .. bbox_max_z | float32 | bounds as read (before alignment) |
//! | has_uv, has_colour, has_texture, has_labels | bool | attributes present |
//! | warnings | utf8 | what was fixed or ignored, `; `-separated (empty if none) |
//! | mesh | binary | the mesh, `RHM1` encoding |

use crate::ingest::Ingest;
use crate::rejection_codes::RejectionCode as Code;
use crate::table;
use rayon::prelude::*;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::names::{join_under, NameError};
use rhpipe_engine::{Item, Rejection, RunContext, ShardContext, ShardOutput, Stage, StageError};
use rhpipe_geometry::{encode, read_mesh, Mesh};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::PathBuf;

/// `import:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImportConfig {
    /// Folder of the reconstructions (relative to the working directory).
    pub root: PathBuf,
    /// Path of one mesh under `root`, without extension; `{identity}`, `{expression}`.
    pub pattern: String,
    /// Extensions tried in order.
    pub extensions: Vec<String>,
    /// Which generator wrote the meshes: `generic` (as is), `trellis` (GLB export is
    /// already Y-up: as is), `hunyuan3d` (faces reversed on export: winding flipped back).
    pub source: SourceAdapter,
    /// A mesh with fewer triangles (after validation) is rejected (`too_few_triangles`): no
    /// head reconstruction is that small, a broken export or a placeholder is.
    pub min_triangles: u32,
}

impl Default for ImportConfig {
    fn default() -> Self {
        ImportConfig {
            root: PathBuf::from("meshes"),
            pattern: "{identity}/{expression}".into(),
            extensions: vec!["glb".into(), "gltf".into(), "obj".into()],
            source: SourceAdapter::Generic,
            min_triangles: 100,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceAdapter {
    Generic,
    Trellis,
    Hunyuan3d,
}

impl SourceAdapter {
    /// Applies the adapter; returns what it did, recorded per row.
    fn apply(self, mesh: &mut Mesh) -> &'static str {
        match self {
            SourceAdapter::Generic => "generic: none",
            SourceAdapter::Trellis => "trellis: none (GLB export is Y-up already)",
            SourceAdapter::Hunyuan3d => {
                mesh.triangles.iter_mut().for_each(|t| t.swap(1, 2));
                mesh.compute_normals();
                "hunyuan3d: face winding flipped back"
            }
        }
    }
}

pub struct Import;

crate::table_row! {
    /// A row of `import`'s table (the module's schema), borrowed from the batch.
    pub struct ImportedMesh<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        /// The mesh file read.
        pub source: &'a str,
        pub sha256: &'a str,
        pub adapter: &'a str,
        pub vertices: u32,
        pub triangles: u32,
        pub degenerate_dropped: u32,
        pub non_manifold_edges: u32,
        pub boundary_edges: u32,
        pub holes: u32,
        pub components: u32,
        pub bbox_min_x: f32,
        pub bbox_min_y: f32,
        pub bbox_min_z: f32,
        pub bbox_max_x: f32,
        pub bbox_max_y: f32,
        pub bbox_max_z: f32,
        pub has_uv: bool,
        pub has_colour: bool,
        pub has_texture: bool,
        pub has_labels: bool,
        pub warnings: &'a str,
        /// `RHM1` encoding.
        pub mesh: &'a [u8],
    }
}

crate::table_row! {
    /// `import`'s rows without their mesh: which file each reconstruction was read from.
    pub struct ImportedDigest<'a> projects ImportedMesh<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub sha256: &'a str,
    }
}

struct Row {
    identity: String,
    expression: String,
    source: String,
    sha256: String,
    adapter: &'static str,
    counts: [u32; 7],
    bounds: [f32; 6],
    flags: [bool; 4],
    warnings: String,
    mesh: Vec<u8>,
}

impl ImportConfig {
    /// The files tried for one item, in order; `Err` when the identity or expression would
    /// make the path leave `root` (names from downloaded data are never trusted as paths).
    fn candidates(&self, identity: &str, expression: &str) -> Result<Vec<PathBuf>, NameError> {
        let stem = self.pattern.replace("{identity}", identity).replace("{expression}", expression);
        self.extensions.iter().map(|ext| join_under(&self.root, &format!("{stem}.{ext}"))).collect()
    }
}

fn import_one(config: &ImportConfig, identity: &str, expression: &str) -> Result<Row, Rejection> {
    let candidates = config.candidates(identity, expression).map_err(|why| {
        Rejection::expression(
            identity,
            expression,
            Code::UnsafeName,
            format!("identity {identity:?}, expression {expression:?}: the mesh path {why}"),
        )
        .whole_identity()
    })?;
    let Some(path) = candidates.iter().find(|p| p.is_file()) else {
        let tried: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
        return Err(Rejection::expression(
            identity,
            expression,
            Code::MissingMesh,
            format!("identity {identity}, expression {expression}: no mesh at {}", tried.join(" or ")),
        )
        .whole_identity());
    };
    let shown = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| {
        Rejection::expression(
            identity,
            expression,
            Code::UnreadableMesh,
            format!("{shown}: identity {identity}, expression {expression}: {e}"),
        )
        .with_source(&shown)
        .whole_identity()
    })?;
    let (mut mesh, report) = read_mesh(path).map_err(|e| {
        Rejection::expression(
            identity,
            expression,
            Code::InvalidMesh,
            format!("identity {identity}, expression {expression}: {e}"),
        )
        .with_source(&shown)
        .whole_identity()
    })?;
    if mesh.triangles.len() < config.min_triangles as usize {
        return Err(Rejection::expression(
            identity,
            expression,
            Code::TooFewTriangles,
            format!("{shown}: identity {identity}, expression {expression}: {} triangle(s) after validation, fewer than import.min_triangles = {}", mesh.triangles.len(), config.min_triangles),
        )
        .with_source(&shown)
        .whole_identity());
    }
    let adapter = config.source.apply(&mut mesh);
    let topology = mesh.topology();
    let (lo, hi) = mesh.bounds();
    Ok(Row {
        identity: identity.to_string(),
        expression: expression.to_string(),
        source: shown,
        sha256: hex::encode(Sha256::digest(&bytes)),
        adapter,
        counts: [
            mesh.positions.len() as u32,
            mesh.triangles.len() as u32,
            report.degenerate_dropped as u32,
            topology.non_manifold_edges as u32,
            topology.boundary_edges as u32,
            topology.holes as u32,
            topology.components as u32,
        ],
        bounds: [lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]],
        flags: [
            mesh.uvs.is_some(),
            mesh.colors.is_some(),
            mesh.texture.is_some(),
            mesh.vertex_labels.is_some() || mesh.face_labels.is_some(),
        ],
        warnings: report.warnings.join("; "),
        mesh: encode::encode(&mesh),
    })
}

impl Stage for Import {
    type Config = ImportConfig;
    const NAME: &'static str = "import";
    const CODE_VERSION: u32 = 2;
    const UPSTREAM: &'static [&'static str] = &[Ingest::NAME];

    fn output_schema(&self) -> SchemaRef {
        ImportedMesh::schema()
    }

    fn input_files(&self, _ctx: &RunContext, config: &ImportConfig) -> Result<Vec<PathBuf>, StageError> {
        // Every file under the root: meshes and what they refer to (MTL, textures, buffers).
        Ok(walkdir::WalkDir::new(&config.root)
            .sort_by_file_name()
            .into_iter()
            .flatten()
            .filter(|e| e.file_type().is_file())
            .map(|e| e.into_path())
            .collect())
    }

    fn run_shard(&self, ctx: &ShardContext, config: &ImportConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let results: Vec<Vec<Result<Row, Rejection>>> = items
            .par_iter()
            .map(|item| {
                let out = item.expressions.iter().map(|e| import_one(config, &item.identity, e)).collect();
                ctx.tick(1);
                out
            })
            .collect();
        let (rows, rejections) = table::split_outcomes(results.into_iter().flatten().map(|r| r.map(std::iter::once)));
        let table_rows: Vec<ImportedMesh> = rows
            .iter()
            .map(|r| ImportedMesh {
                identity: &r.identity,
                expression: &r.expression,
                source: &r.source,
                sha256: &r.sha256,
                adapter: r.adapter,
                vertices: r.counts[0],
                triangles: r.counts[1],
                degenerate_dropped: r.counts[2],
                non_manifold_edges: r.counts[3],
                boundary_edges: r.counts[4],
                holes: r.counts[5],
                components: r.counts[6],
                bbox_min_x: r.bounds[0],
                bbox_min_y: r.bounds[1],
                bbox_min_z: r.bounds[2],
                bbox_max_x: r.bounds[3],
                bbox_max_y: r.bounds[4],
                bbox_max_z: r.bounds[5],
                has_uv: r.flags[0],
                has_colour: r.flags[1],
                has_texture: r.flags[2],
                has_labels: r.flags[3],
                warnings: &r.warnings,
                mesh: &r.mesh,
            })
            .collect();
        Ok(ShardOutput { table: ImportedMesh::write(&table_rows)?, rejections })
    }
}
