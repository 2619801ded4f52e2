//! Stage `register`: every expression as the *neutral's* mesh moved by a deformation, so
//! `v(w) = v0 + sum_t w_t (v_t - v0)` animates it (paper Sec. 3.2-3.3). Per identity the
//! neutral gets K anchors and N queries (`rhpipe_motion`), each query and each neutral
//! vertex its K' skinning weights; then, per method in `register.methods`:
//!
//! - `identity`: the neutral unchanged for every expression (the floor of every table).
//! - `optim`: `rhpipe_motion::optim` — coarse-to-fine registration to the aligned target,
//!   matching positions and voxel tokens (segmentation eye/mouth + albedo from `voxelize`).
//! - `reghead`: the paper's feed-forward network (`rhpipe_reghead`), weights from
//!   `register.reghead.weights` (the `train` stage writes them); the same rig as `optim`.
//! - `reghead_fit` (rhpipe's, not the paper's): `reghead`'s transforms refined by `optim`'s
//!   local stage towards the target surface (`rhpipe_motion::optim::refine`, on the budget
//!   of `register.reghead_fit`), for a user who trades a little time for surface adherence.
//! - any name in `register.imported` (ActionMesh, V2M4, T2Bs, a RegHead run, ...): one
//!   prediction mesh per item read from the configured pattern, any topology; a mesh with
//!   the neutral's vertex count and triangles (in any order, each keeping its winding) is a
//!   corresponded blendshape, any other is
//!   kept as a mesh (evaluation fits it to the target neutral first).
//!
//! With `register.ground_truth` (the fixture's `ground_truth/`: registered blendshapes in
//! the neutral input's frame, one topology per identity), every corresponded row gets its
//! mean per-vertex error against the truth, in units of head size (the canonical frame's
//! largest extent is 1), overall and inside the eye and mouth labels. Each neutral vertex
//! is located on the truth's neutral (closest point, barycentric) and followed to the
//! truth's expression. The truth must show it was made for the imported reconstructions
//! (`provenance.json`, see `truth`), else its identity or expression has no score.
//!
//! Output schema (one row per identity x expression x method, the neutral included):
//!
//! | column | type | meaning |
//! |---|---|---|
//! | identity, expression, method | utf8 | the item and the method |
//! | corresponded | bool | the mesh has the neutral's topology (a blendshape) |
//! | vertices | uint32 | vertex count of `mesh` |
//! | mesh | binary (null if `problem`) | the prediction, `RHM1` (positions, recomputed normals, the neutral's colours/uvs/texture/labels) |
//! | anchors | list<float32> (null unless `optim` / `reghead` / `reghead_fit`) | K x 3 anchor positions on the neutral |
//! | transforms | list<float32> (null unless `optim` / `reghead` / `reghead_fit`) | K x 13 per anchor: scale, rotation (row-major 9), translation — `phi(q) = s R (q - a) + a + t` |
//! | seconds | float64 | wall time of this expression (measured: the one column that differs between runs) |
//! | identity_seconds | float64 | wall time of the identity's whole set for this method, anchor set-up included (the paper's "Time") |
//! | gt_error, gt_error_eye, gt_error_mouth | float32 (null without truth) | mean per-vertex distance to the ground truth |
//! | trained_on | bool (null unless `reghead` / `reghead_fit`) | the network's weights were trained on this identity (its checkpoint says): `report` then leaves the identity out |
//! | problem | utf8 (null if fine) | why an imported prediction is missing or unreadable |

mod anchors;
mod blendshapes;
mod config;
mod imported;
mod inputs;
mod schema;
#[cfg(test)]
mod tests;

use crate::align::Align;
use crate::import::Import;
use crate::mesh_rows::MESH;
use crate::voxelize::Voxelize;
use anchors::*;
use imported::*;
use schema::Row;

pub use blendshapes::{blendshape_sets, BlendshapeError, BlendshapeSet};
pub use config::{Method, RegheadFitConfig, RegheadMethodConfig, RegisterConfig, RegisterError};
pub(crate) use inputs::{gather_inputs, reconstruction_digests, Pending, RegistrationInputs};
pub use schema::{Outcome, Registered, Score, SCORE_COLUMNS};

mod truth;

use crate::mesh_rows::MeshAt;
use crate::rejection_codes::RejectionCode as Code;
use crate::table;
use rayon::prelude::*;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::streamed::StreamedColumn;
use rhpipe_engine::{Item, Rejection, RunContext, ShardContext, ShardOutput, Stage, StageError};
use rhpipe_geometry::rng::Rng;
use rhpipe_geometry::voxel::VoxelField;
use rhpipe_geometry::{encode, Mesh, Vec3};
use rhpipe_motion::optim::{self, OptimConfig};
use rhpipe_motion::skinning::SkinningConfig;
use rhpipe_motion::{deform, PivotedSimilarity, Rig, RigConfig, SurfaceSampler};
use rhpipe_reghead::neighbourhood::TokenField;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use truth::{Location, Truth};

pub struct Register;

/// The identity's ground truth (when configured, readable and made for these
/// reconstructions: `truth`) and where the neutral's vertices lie on it.
fn truth_of(
    config: &RegisterConfig,
    device: &rhpipe_render::Device,
    item: &Item,
    inputs: &RegistrationInputs,
    neutral_name: &str,
    neutral: &Mesh,
) -> Option<(Truth, Vec<Location>)> {
    let (root, transform) = (config.ground_truth.as_ref()?, inputs.neutral_transform.as_ref()?);
    match Truth::load(
        device,
        &root.join(&item.identity),
        &item.identity,
        &item.expressions,
        neutral_name,
        transform,
        &inputs.reconstructions,
    ) {
        Ok(t) => {
            let located = t.locate(&neutral.positions);
            Some((t, located))
        }
        Err(m) => {
            tracing::warn!("identity {}: no ground-truth score: {m}", item.identity);
            None
        }
    }
}

/// Every method's rows for one identity.
fn identity_rows(
    config: &RegisterConfig,
    neutral_name: &str,
    device: &rhpipe_render::Device,
    item: &Item,
    inputs: &RegistrationInputs,
    reghead: Option<&rhpipe_reghead::Registrar>,
) -> Result<Vec<Row>, Rejection> {
    let reject = |code: Code, message: String| {
        Rejection::identity(&item.identity, code, format!("identity {}: {message}", item.identity))
    };
    if config.held_out_only && reghead.is_some_and(|m| m.meta.training_identities.contains(&item.identity)) {
        return Ok(Vec::new());
    }
    let neutral = inputs
        .meshes
        .get(neutral_name)
        .ok_or_else(|| reject(Code::MissingNeutral, format!("no aligned `{neutral_name}` mesh")))?;
    // The truth is a score, not an input: where it is missing or unreadable the rows have
    // no gt_error (and a warning says why); the registration itself goes on.
    let truth = truth_of(config, device, item, inputs, neutral_name, neutral);
    // OBJ reconstructions carry face labels only (the side-car): the score's regions then
    // come from the faces around each vertex.
    let labels = neutral.labels_per_vertex();
    let labels = labels.as_deref();
    let gt = |expression: &str, positions: &[Vec3]| {
        truth.as_ref().map(|(t, located)| t.errors(expression, located, positions, labels))
    };
    let mut rows = Vec::new();
    for method in &config.methods {
        let started = Instant::now();
        match method {
            Method::NoMotion => {
                for e in &item.expressions {
                    let t = Instant::now();
                    rows.push(Row {
                        expression: e.clone(),
                        method: method.name().to_string(),
                        corresponded: true,
                        mesh: Some(neutral.clone()),
                        seconds: t.elapsed().as_secs_f64(),
                        gt: gt(e, &neutral.positions),
                        ..Row::default()
                    });
                }
            }
            Method::Optim | Method::Reghead | Method::RegheadFit => {
                // The network runs at `optim`'s K unless told otherwise (the budget every
                // anchor method is compared at; it runs at any K, the anchors being drawn
                // from the distribution it was trained on), on the fixed layout if it was
                // trained on it.
                let reghead = reghead.filter(|_| method.uses_network());
                let (anchors, fixed_anchors) = match reghead {
                    Some(model) => (
                        config.reghead.anchors.unwrap_or(config.anchors),
                        config.fixed_anchors || model.training_fixed_anchors(),
                    ),
                    None => (config.anchors, config.fixed_anchors),
                };
                // The network predicts the anchors' transforms from voxel tokens alone: the
                // dense queries (and their skinning) are `optim`'s, so `reghead` draws none
                // (they are drawn after the anchors, which they leave unchanged).
                let queries = if *method == Method::Reghead { 0 } else { config.queries };
                let rig = rig_of(neutral, &item.identity, config, anchors, queries, fixed_anchors);
                let anchors_flat: Vec<f32> = rig.anchors.iter().flatten().copied().collect();
                let register_to = anchor_method(method, config, neutral_name, item, inputs, &rig, reghead)?;
                // The targets are independent (each draws from its own stream): registered in
                // parallel, collected in order — a shard's last identity alone keeps every core
                // busy.
                let registered = item
                    .expressions
                    .par_iter()
                    .map(|e| {
                        let t = Instant::now();
                        let transforms = if e == neutral_name {
                            vec![PivotedSimilarity::IDENTITY; rig.anchors.len()]
                        } else {
                            register_to(e)?
                        };
                        Ok((transforms, t.elapsed()))
                    })
                    .collect::<Result<Vec<_>, Rejection>>()?;
                let vertex_skinning = rig.skin(&neutral.positions);
                for (e, (transforms, registering)) in item.expressions.iter().zip(registered) {
                    let t = Instant::now() - registering;
                    let positions = deform(&neutral.positions, &vertex_skinning, &rig.anchors, &transforms);
                    let flat: Vec<f32> = transforms.iter().flat_map(|t| t.to_row()).collect();
                    let error = gt(e, &positions);
                    let trained_on = reghead.map(|m| m.meta.training_identities.contains(&item.identity));
                    rows.push(Row {
                        expression: e.clone(),
                        method: method.name().to_string(),
                        corresponded: true,
                        mesh: Some(neutral.with_positions(positions)),
                        anchors: Some(anchors_flat.clone()),
                        transforms: Some(flat),
                        seconds: t.elapsed().as_secs_f64(),
                        gt: error,
                        trained_on,
                        ..Row::default()
                    });
                }
            }
            Method::Imported(name) => rows.extend(
                imported_rows(config, name, item, neutral, &gt)
                    .map_err(|e| reject(Code::UnknownMethod, e.to_string()))?,
            ),
        }
        let total = started.elapsed().as_secs_f64();
        let first = rows.len() - item.expressions.len();
        rows[first..].iter_mut().for_each(|r| r.identity_seconds = total);
    }
    Ok(rows)
}

/// `reghead`'s registration of one identity by `registrar`, as `register` makes it (what
/// `train`'s learning curve scores): per expression of `item`, in its order, the mesh and
/// its overall ground-truth error (None without `config.ground_truth`).
#[cfg_attr(not(feature = "torch"), allow(dead_code))]
pub(crate) fn reghead_meshes(
    config: &RegisterConfig,
    neutral_name: &str,
    device: &rhpipe_render::Device,
    item: &Item,
    inputs: &RegistrationInputs,
    registrar: &rhpipe_reghead::Registrar,
) -> Result<Vec<(String, Mesh, Option<f32>)>, Rejection> {
    let config = RegisterConfig { methods: vec![Method::Reghead], held_out_only: false, ..config.clone() };
    Ok(identity_rows(&config, neutral_name, device, item, inputs, Some(registrar))?
        .into_iter()
        .filter_map(|row| Some((row.expression, row.mesh?, row.gt.and_then(|gt| gt[0]))))
        .collect())
}

/// The network's weights when `reghead` or `reghead_fit` is one of `register.methods`.
fn load_reghead(config: &RegisterConfig) -> Result<Option<rhpipe_reghead::Registrar>, RegisterError> {
    match config.runs_network() {
        true => Ok(Some(rhpipe_reghead::Registrar::load(&config.reghead.weights, &config.reghead.device)?)),
        false => Ok(None),
    }
}

impl Stage for Register {
    type Config = RegisterConfig;
    const NAME: &'static str = "register";
    const CODE_VERSION: u32 = 3;
    const HAS_SUMMARY: bool = true;
    const SUMMARY_COLUMNS: &'static [&'static str] = SCORE_COLUMNS;
    /// Items and voxel tokens from `voxelize`, meshes and transforms from `align`, the
    /// reconstructions' digests from `import` (what a ground truth must belong to).
    const UPSTREAM: &'static [&'static str] = &[Voxelize::NAME, Align::NAME, Import::NAME];
    const UPSTREAM_COLUMNS: &'static [(&'static str, &'static [&'static str])] =
        &[(Import::NAME, crate::import::ImportedDigest::COLUMNS)];
    /// The aligned meshes are read per identity, when it is registered (`crate::mesh_rows`).
    const UPSTREAM_STREAMED: &'static [(&'static str, &'static str)] = &[(Align::NAME, MESH)];
    const GLOBAL_PARAMS: &'static [&'static str] = &["vocabulary.neutral"];

    fn output_schema(&self) -> SchemaRef {
        Registered::schema()
    }

    fn input_files(&self, _ctx: &RunContext, config: &RegisterConfig) -> Result<Vec<PathBuf>, StageError> {
        let walk = |root: &Path| -> Vec<PathBuf> {
            walkdir::WalkDir::new(root)
                .sort_by_file_name()
                .into_iter()
                .flatten()
                .filter(|e| e.file_type().is_file())
                .map(|e| e.into_path())
                .collect()
        };
        let mut files: Vec<PathBuf> = config.ground_truth.as_deref().map(walk).unwrap_or_default();
        if config.runs_network() {
            files.push(config.reghead.weights.clone());
        }
        for pattern in config.imported.values() {
            // The folder above the first placeholder holds every prediction.
            let fixed = pattern.split('{').next().unwrap_or_default();
            let root = if fixed.ends_with('/') {
                PathBuf::from(fixed)
            } else {
                PathBuf::from(fixed).parent().map(Path::to_path_buf).unwrap_or_default()
            };
            files.extend(walk(&root));
        }
        Ok(files)
    }

    fn run_shard(
        &self,
        ctx: &ShardContext,
        config: &RegisterConfig,
        items: &[Item],
    ) -> Result<ShardOutput, StageError> {
        config.check_methods()?;
        if config.held_out_only && !config.runs_network() {
            return Err(RegisterError::HeldOutWithoutReghead.into());
        }
        // The network is loaded once per shard; a missing or foreign checkpoint fails the
        // stage (a config error, not one identity's).
        let reghead = load_reghead(config)?;
        let device = rhpipe_render::Device::new("verbose=0").map_err(RegisterError::from)?;
        let pending = gather_inputs(
            ctx.upstream(Align::NAME)?,
            Some(ctx.streamed(Align::NAME, MESH)?),
            ctx.upstream(Voxelize::NAME)?,
            &ctx.run.vocabulary.neutral,
        )?;
        let digests = reconstruction_digests(ctx.upstream(Import::NAME)?)?;
        let empty = Pending::default();
        let outcomes: Vec<Result<Vec<(String, Row)>, Rejection>> = items
            .par_iter()
            .map(|item| {
                let mut inputs = pending.get(item.identity.as_str()).unwrap_or(&empty).decode();
                inputs.reconstructions = digests.get(&item.identity).cloned().unwrap_or_default();
                let out = identity_rows(config, &ctx.run.vocabulary.neutral, &device, item, &inputs, reghead.as_ref());
                ctx.tick(1);
                out.map(|rows| rows.into_iter().map(|r| (item.identity.clone(), r.encoded())).collect())
            })
            .collect();
        let (rows, rejections) = table::split_outcomes(outcomes);
        let table_rows: Vec<Registered> = rows
            .iter()
            .map(|(identity, r)| {
                let gt = r.gt.unwrap_or_default();
                Registered {
                    identity,
                    expression: &r.expression,
                    method: &r.method,
                    corresponded: r.corresponded,
                    vertices: r.encoded.as_ref().map_or(0, |(_, vertices)| *vertices),
                    mesh: r.encoded.as_ref().map(|(bytes, _)| bytes.as_slice()),
                    anchors: r.anchors.as_deref(),
                    transforms: r.transforms.as_deref(),
                    seconds: r.seconds,
                    identity_seconds: r.identity_seconds,
                    gt_error: gt[0],
                    gt_error_eye: gt[1],
                    gt_error_mouth: gt[2],
                    trained_on: r.trained_on,
                    problem: r.problem.as_deref(),
                }
            })
            .collect();
        Ok(ShardOutput { table: Registered::write(&table_rows)?, rejections })
    }

    /// The ground-truth correspondence error per method (when the truth is configured), and
    /// the mean time per identity.
    fn summary(&self, config: &RegisterConfig, output: &[RecordBatch]) -> Option<String> {
        let mut by_method: BTreeMap<String, ([f64; 3], [usize; 3], BTreeMap<String, f64>)> = BTreeMap::new();
        for row in Score::read(output).ok()? {
            let entry = by_method.entry(row.method.to_string()).or_default();
            entry.2.insert(row.identity.to_string(), row.identity_seconds);
            for (k, error) in row.gt_errors().iter().enumerate() {
                if let Some(e) = error {
                    entry.0[k] += f64::from(*e);
                    entry.1[k] += 1;
                }
            }
        }
        if by_method.is_empty() {
            return None;
        }
        let cell = |sum: f64, n: usize| if n == 0 { "-".to_string() } else { format!("{:.5}", sum / n as f64) };
        let mut text =
            format!("{:<12} {:>10} {:>10} {:>10} {:>12}\n", "method", "gt_error", "eye", "mouth", "s/identity");
        for (method, (sums, counts, times)) in &by_method {
            let mean_time = times.values().sum::<f64>() / times.len().max(1) as f64;
            text.push_str(&format!(
                "{method:<12} {:>10} {:>10} {:>10} {mean_time:>12.3}\n",
                cell(sums[0], counts[0]),
                cell(sums[1], counts[1]),
                cell(sums[2], counts[2])
            ));
        }
        text.push_str("(gt_error: mean per-vertex distance to the ground-truth blendshape, head size = 1, every expression incl. the neutral)");
        if config.runs_network() {
            // `dag` and `status` list `train` as missing when it never ran: say where the
            // network came from instead.
            text.push_str(&format!(
                "\nreghead's weights: {} (register.reghead.weights; the `train` stage writes others when run by name)",
                config.reghead.weights.display()
            ));
        }
        Some(text)
    }
}
