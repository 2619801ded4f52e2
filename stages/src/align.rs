//! Stage `align`: the canonical frame of `../shared/PROTOCOL.md`. Per identity, the neutral
//! is scaled so its bounding box's largest extent is 1 and centred at the origin (TRELLIS's
//! `normalize_scene`); every expression gets the same transform, after a rigid ICP
//! alignment to the neutral that removes the reconstruction's inter-expression drift.
//!
//! Guarding the expression's own motion: ICP must not rotate an open jaw shut. It is
//! initialised at the identity (generations share the frame roughly), estimates a *rigid*
//! transform only, and is *trimmed*: each iteration keeps the `trim_fraction` of
//! correspondences with the smallest distances, so the regions that moved (jaw, eyelids,
//! brows) — which have the largest residuals — do not pull the fit. Tested with a large
//! local deformation plus a known drift (`tests/align.rs`).
//!
//! Output schema (one row per identity x expression):
//!
//! | column | type | meaning |
//! |---|---|---|
//! | identity, expression | utf8 | the item |
//! | scale | float64 | the identity's normalisation scale (1 / largest extent of the neutral) |
//! | transform | list<float64> | 16 values, column-major 4x4: input mesh -> canonical frame |
//! | drift_rotation_deg | float64 | rotation of the ICP part (0 for the neutral) |
//! | drift_translation | float64 | length of the ICP translation, canonical units |
//! | residual_rms | float32 | RMS distance of the kept correspondences after alignment |
//! | kept_pairs | uint32 | correspondences kept by the trimming in the last iteration |
//! | iterations | uint32 | ICP iterations run |
//! | mesh | binary | the aligned mesh, `RHM1` encoding |

use crate::filter::Filter;
use crate::import::Import;
use crate::rejection_codes::RejectionCode as Code;
use crate::table;
use rayon::prelude::*;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::{Item, Rejection, ShardContext, ShardOutput, Stage, StageError};
use rhpipe_geometry::mesh::norm;
use rhpipe_geometry::{encode, Mesh, Similarity, Vec3};
use rhpipe_render::{Device, Scene};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `align:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignConfig {
    /// ICP iterations at most.
    pub iterations: u32,
    /// Expression vertices used as ICP samples (evenly strided, deterministic).
    pub samples: u32,
    /// Fraction of correspondences kept each iteration (smallest distances).
    pub trim_fraction: f64,
    /// Correspondences farther than this (canonical units) are never used.
    pub max_distance: f32,
    /// Stop when an iteration's step (rotation in radians + translation length) is below this.
    pub tolerance: f64,
    /// Reject the identity (`extent_mismatch`) when an expression's bounding-box diagonal is
    /// more than this many times the neutral's, or less than its inverse: a mesh exported in
    /// other units or a fragment, which alignment would silently shrink or blow up.
    pub max_extent_ratio: f64,
    /// Reject the identity (`alignment_failed`) when ICP kept fewer correspondences than
    /// this in its last iteration: the expression does not overlap the neutral.
    pub min_kept_pairs: u32,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            iterations: 30,
            samples: 4000,
            trim_fraction: 0.6,
            max_distance: 0.2,
            tolerance: 1e-8,
            max_extent_ratio: 2.0,
            min_kept_pairs: 100,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AlignError {
    #[error("Embree: {0}")]
    Embree(#[from] rhpipe_render::EmbreeError),
}

pub struct Align;

crate::table_row! {
    /// A row of `align`'s table (the module's schema), borrowed from the batch.
    pub struct AlignedMesh<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub scale: f64,
        /// Column-major 4x4 (glTF's layout) taking the imported mesh into the canonical frame.
        pub transform: &'a [f64],
        pub drift_rotation_deg: f64,
        pub drift_translation: f64,
        pub residual_rms: f32,
        pub kept_pairs: u32,
        pub iterations: u32,
        /// `RHM1` encoding, in the canonical frame.
        pub mesh: &'a [u8],
    }
}

crate::table_row! {
    /// `align`'s rows without their mesh, for a consumer that streams the meshes from the
    /// cache (`Stage::UPSTREAM_STREAMED`).
    pub struct AlignedTransform<'a> projects AlignedMesh<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub transform: &'a [f64],
    }
}

/// Scale-and-centre of the neutral: largest bbox extent -> 1, bbox centre -> origin.
pub fn normalization(neutral: &Mesh) -> Similarity {
    Similarity::fitting_box(neutral.bounds(), 1.0)
}

/// Result of aligning one expression to the neutral.
#[derive(Debug, Clone)]
pub struct IcpResult {
    pub transform: Similarity,
    pub residual_rms: f32,
    pub kept_pairs: usize,
    pub iterations: u32,
}

/// Trimmed rigid point-to-plane ICP of `moving` onto the surface of `fixed` (both in the
/// canonical frame; `fixed_scene` is the BVH of `fixed_mesh`). Point-to-plane converges in a
/// few iterations where point-to-point crawls along smooth surfaces.
pub fn icp(fixed_scene: &Scene, fixed_mesh: &Mesh, moving: &Mesh, config: &AlignConfig) -> IcpResult {
    let n = moving.positions.len();
    let count = (config.samples as usize).clamp(1, n.max(1));
    let samples: Vec<Vec3> = (0..count).map(|i| moving.positions[i * n / count]).collect();
    let face_normal = |t: u32| {
        let [a, b, c] = fixed_mesh.triangles[t as usize].map(|v| fixed_mesh.positions[v as usize]);
        rhpipe_geometry::mesh::normalize(rhpipe_geometry::mesh::cross(
            rhpipe_geometry::mesh::sub(b, a),
            rhpipe_geometry::mesh::sub(c, a),
        ))
    };
    // Kept correspondences for a transform: (distance, sample, moved point, closest point, normal).
    let correspond = |current: &Similarity| {
        let mut pairs: Vec<(f32, usize, Vec3, Vec3, Vec3)> = samples
            .par_iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let moved = current.apply(*p);
                fixed_scene.closest_point(moved, config.max_distance).map(|(q, t, d)| (d, i, moved, q, face_normal(t)))
            })
            .collect();
        // Deterministic trimming: by distance, ties by sample index.
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        pairs.truncate(((pairs.len() as f64) * config.trim_fraction).ceil() as usize);
        pairs
    };
    let rms = |pairs: &[(f32, usize, Vec3, Vec3, Vec3)]| {
        (pairs.iter().map(|p| f64::from(p.0).powi(2)).sum::<f64>() / pairs.len().max(1) as f64).sqrt() as f32
    };
    let mut current = Similarity::IDENTITY;
    let mut iterations = 0;
    for iteration in 1..=config.iterations {
        iterations = iteration;
        let pairs = correspond(&current);
        let Some(step) = point_to_plane_step(&pairs) else { break };
        current = step.after(&current);
        let change =
            step.rotation_angle_deg().to_radians() + step.translation.iter().map(|t| t * t).sum::<f64>().sqrt();
        if change < config.tolerance {
            break;
        }
    }
    let pairs = correspond(&current);
    IcpResult { transform: current, residual_rms: rms(&pairs), kept_pairs: pairs.len(), iterations }
}

/// One Gauss-Newton step of point-to-plane ICP: the small rotation w and translation t
/// minimising sum ((p + w x p + t - q) . n)^2, as a rigid transform.
fn point_to_plane_step(pairs: &[(f32, usize, Vec3, Vec3, Vec3)]) -> Option<Similarity> {
    if pairs.len() < 6 {
        return None;
    }
    let mut ata = [[0.0f64; 6]; 6];
    let mut atb = [0.0f64; 6];
    for &(_, _, p, q, nrm) in pairs {
        let (p, q, nrm) = (p.map(f64::from), q.map(f64::from), nrm.map(f64::from));
        let c = [p[1] * nrm[2] - p[2] * nrm[1], p[2] * nrm[0] - p[0] * nrm[2], p[0] * nrm[1] - p[1] * nrm[0]];
        let row = [c[0], c[1], c[2], nrm[0], nrm[1], nrm[2]];
        let r = (q[0] - p[0]) * nrm[0] + (q[1] - p[1]) * nrm[1] + (q[2] - p[2]) * nrm[2];
        for i in 0..6 {
            atb[i] += row[i] * r;
            for j in 0..6 {
                ata[i][j] += row[i] * row[j];
            }
        }
    }
    let x = solve6(ata, atb)?;
    let w = [x[0], x[1], x[2]];
    let angle = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    let rotation = if angle < 1e-15 {
        Similarity::IDENTITY.rotation
    } else {
        let [ax, ay, az] = w.map(|c| c / angle);
        let (s, c) = angle.sin_cos();
        let t = 1.0 - c;
        [
            [t * ax * ax + c, t * ax * ay - s * az, t * ax * az + s * ay],
            [t * ax * ay + s * az, t * ay * ay + c, t * ay * az - s * ax],
            [t * ax * az - s * ay, t * ay * az + s * ax, t * az * az + c],
        ]
    };
    Some(Similarity { scale: 1.0, rotation, translation: [x[3], x[4], x[5]] })
}

/// Solves a 6x6 system by Gaussian elimination with partial pivoting; `None` if singular
/// (e.g. correspondences all on one plane, where the fit is under-determined).
fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> Option<[f64; 6]> {
    let scale = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-300);
    for col in 0..6 {
        let pivot = (col..6).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 * scale {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in (col + 1)..6 {
            let f = a[row][col] / a[col][col];
            for k in col..6 {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 6];
    for row in (0..6).rev() {
        let sum: f64 = ((row + 1)..6).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - sum) / a[row][row];
    }
    Some(x)
}

struct Row {
    identity: String,
    expression: String,
    scale: f64,
    transform: [f64; 16],
    rotation_deg: f64,
    translation: f64,
    residual: f32,
    kept: u32,
    iterations: u32,
    mesh: Vec<u8>,
}

/// Puts the imported file of the expression at fault into each rejection (message and
/// `source`): the user fixes files, not (identity, expression) pairs.
fn name_the_mesh_files(rejections: &mut [Rejection], import: &[RecordBatch]) -> Result<(), table::TableError> {
    let mut sources: BTreeMap<(String, String), String> = BTreeMap::new();
    for row in crate::import::ImportedMesh::read(import)? {
        sources.insert((row.identity.to_string(), row.expression.to_string()), row.source.to_string());
    }
    for r in rejections.iter_mut().filter(|r| r.source.is_none()) {
        if let Some(file) = r.expression.as_ref().and_then(|e| sources.get(&(r.identity.clone(), e.clone()))) {
            r.message = format!("{file}: {}", r.message);
            r.source = Some(file.clone());
        }
    }
    Ok(())
}

/// Length of the mesh's bounding-box diagonal (as read, before alignment).
fn diagonal(mesh: &Mesh) -> f64 {
    let (lo, hi) = mesh.bounds();
    f64::from(norm([hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]]))
}

fn align_identity(
    device: &Device,
    config: &AlignConfig,
    neutral_name: &str,
    identity: &str,
    meshes: &BTreeMap<&str, &[u8]>,
    order: &[String],
) -> Result<Vec<Row>, Rejection> {
    let decode = |expression: &str, bytes: &[u8]| {
        encode::decode(bytes).map_err(|e| {
            Rejection::expression(
                identity,
                expression,
                Code::CorruptMeshRow,
                format!("identity {identity}, expression {expression}: {e}"),
            )
            .whole_identity()
        })
    };
    let Some(neutral_bytes) = meshes.get(neutral_name) else {
        return Err(Rejection::expression(
            identity,
            neutral_name,
            Code::MissingNeutral,
            format!("identity {identity}: no imported mesh for the neutral expression {neutral_name}"),
        )
        .whole_identity());
    };
    let neutral = decode(neutral_name, neutral_bytes)?;
    let normalize = normalization(&neutral);
    let canonical_neutral = neutral.transformed(&normalize);
    let scene = device.scene(&canonical_neutral).map_err(|e| {
        Rejection::expression(identity, neutral_name, Code::RenderError, format!("identity {identity}: {e}"))
            .whole_identity()
    })?;
    let mut rows = Vec::new();
    for (expression, bytes) in order.iter().filter_map(|e| Some((e, *meshes.get(e.as_str())?))) {
        let mesh = decode(expression, bytes)?;
        let reject = |code: Code, message: String| {
            Rejection::expression(
                identity,
                expression,
                code,
                format!("identity {identity}, expression {expression}: {message}"),
            )
            .whole_identity()
        };
        let ratio = diagonal(&mesh) / diagonal(&neutral).max(f64::MIN_POSITIVE);
        if !(ratio <= config.max_extent_ratio && ratio * config.max_extent_ratio >= 1.0) {
            return Err(reject(Code::ExtentMismatch, format!("bounding-box diagonal {ratio:.3} x the neutral's ({neutral_name}), outside align.max_extent_ratio = {} (other units, or a fragment?)", config.max_extent_ratio)));
        }
        let canonical = mesh.transformed(&normalize);
        let (drift, residual, kept, iterations) = if expression == neutral_name {
            (Similarity::IDENTITY, 0.0, canonical.positions.len(), 0)
        } else {
            let r = icp(&scene, &canonical_neutral, &canonical, config);
            if r.kept_pairs < config.min_kept_pairs as usize {
                return Err(reject(Code::AlignmentFailed, format!("ICP kept {} correspondence(s) within align.max_distance = {} of the neutral, fewer than align.min_kept_pairs = {}", r.kept_pairs, config.max_distance, config.min_kept_pairs)));
            }
            (r.transform, r.residual_rms, r.kept_pairs, r.iterations)
        };
        let total = drift.after(&normalize);
        let aligned = mesh.transformed(&total);
        rows.push(Row {
            identity: identity.to_string(),
            expression: expression.clone(),
            scale: normalize.scale,
            transform: total.to_matrix(),
            rotation_deg: drift.rotation_angle_deg(),
            translation: norm(drift.translation.map(|t| t as f32)) as f64,
            residual,
            kept: kept as u32,
            iterations,
            mesh: encode::encode(&aligned),
        });
    }
    Ok(rows)
}

impl Stage for Align {
    type Config = AlignConfig;
    const NAME: &'static str = "align";
    const CODE_VERSION: u32 = 1;
    /// Items from `filter` (what annotators accepted), meshes from `import`.
    const UPSTREAM: &'static [&'static str] = &[Filter::NAME, Import::NAME];
    const GLOBAL_PARAMS: &'static [&'static str] = &["vocabulary.neutral"];

    fn output_schema(&self) -> SchemaRef {
        AlignedMesh::schema()
    }

    fn run_shard(&self, ctx: &ShardContext, config: &AlignConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let device = Device::new("verbose=0").map_err(AlignError::from)?;
        let mut by_identity: BTreeMap<&str, BTreeMap<&str, &[u8]>> = BTreeMap::new();
        for row in crate::import::ImportedMesh::read(ctx.upstream(Import::NAME)?)? {
            by_identity.entry(row.identity).or_default().insert(row.expression, row.mesh);
        }
        let neutral = &ctx.run.vocabulary.neutral;
        let results: Vec<Result<Vec<Row>, Rejection>> = items
            .par_iter()
            .map(|item| {
                let empty = BTreeMap::new();
                let meshes = by_identity.get(item.identity.as_str()).unwrap_or(&empty);
                let out = align_identity(&device, config, neutral, &item.identity, meshes, &item.expressions);
                ctx.tick(1);
                out
            })
            .collect();
        let (rows, mut rejections) = table::split_outcomes(results);
        name_the_mesh_files(&mut rejections, ctx.upstream(Import::NAME)?)?;
        let table_rows: Vec<AlignedMesh> = rows
            .iter()
            .map(|r| AlignedMesh {
                identity: &r.identity,
                expression: &r.expression,
                scale: r.scale,
                transform: &r.transform,
                drift_rotation_deg: r.rotation_deg,
                drift_translation: r.translation,
                residual_rms: r.residual,
                kept_pairs: r.kept,
                iterations: r.iterations,
                mesh: &r.mesh,
            })
            .collect();
        Ok(ShardOutput { table: AlignedMesh::write(&table_rows)?, rejections })
    }
}
