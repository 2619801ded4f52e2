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
//! | anchors | list<float32> (null unless `optim` / `reghead`) | K x 3 anchor positions on the neutral |
//! | transforms | list<float32> (null unless `optim` / `reghead`) | K x 13 per anchor: scale, rotation (row-major 9), translation — `phi(q) = s R (q - a) + a + t` |
//! | seconds | float64 | wall time of this expression (measured: the one column that differs between runs) |
//! | identity_seconds | float64 | wall time of the identity's whole set for this method, anchor set-up included (the paper's "Time") |
//! | gt_error, gt_error_eye, gt_error_mouth | float32 (null without truth) | mean per-vertex distance to the ground truth |
//! | trained_on | bool (null unless `reghead`) | the network's weights were trained on this identity (its checkpoint says): `report` then leaves the identity out |
//! | problem | utf8 (null if fine) | why an imported prediction is missing or unreadable |

mod truth;

use crate::mesh_rows::MeshAt;
use crate::rejection_codes::RejectionCode as Code;
use crate::table::{self, column};
use rayon::prelude::*;
use rhpipe_engine::arrow::array::{
    Array, ArrayRef, BinaryArray, BooleanArray, Float32Array, Float32Builder, Float64Array, ListArray, ListBuilder,
    StringArray, UInt32Array,
};
use rhpipe_engine::arrow::datatypes::{DataType, Field, Float64Type, Schema, SchemaRef};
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
use std::sync::Arc;
use std::time::Instant;
use truth::{Location, Truth};

/// `register:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegisterConfig {
    /// Methods to run, each giving its own rows (`method` column): `identity`, `optim`,
    /// `reghead`, or a name of `imported` ([`Method`]).
    pub methods: Vec<String>,
    /// K: anchors on the neutral.
    pub anchors: usize,
    /// N: dense query points on the neutral (the neutral's vertices are queries too).
    pub queries: usize,
    /// Seed of the anchor (and query) draw; each identity draws from its own stream.
    pub anchor_seed: u64,
    /// Ablation: a seed-free farthest-point anchor layout instead of the stochastic draw.
    pub fixed_anchors: bool,
    /// Points sampled on each target for matching (`optim`).
    pub target_samples: usize,
    /// K': anchors per query.
    pub skinning_neighbours: usize,
    /// Normal axis of the skinning covariance relative to the tangential ones.
    pub normal_ratio: f32,
    pub optim: OptimConfig,
    pub reghead: RegheadMethodConfig,
    /// Imported methods: name -> path pattern with `{identity}` and `{expression}`
    /// (`.obj`, `.gltf`, `.glb`), e.g. `predictions/actionmesh/{identity}/{expression}.glb`.
    pub imported: BTreeMap<String, String>,
    /// Voxel feature channels the `optim` matcher compares, besides the segmentation (eye,
    /// mouth). Default (unset): the albedo channels 4-6 of `voxelize.features=geometry`, and
    /// none for a TRELLIS latent, whose channels have no fixed meaning (name them to use them).
    pub feature_channels: Option<Vec<usize>>,
    /// Ground-truth registered blendshapes `<root>/<identity>/<expression>.glb` (fixture).
    pub ground_truth: Option<PathBuf>,
    /// Register only the identities the `reghead` weights were not trained on (needs
    /// `reghead` in `methods`): every method then scores the same held-out heads, and a
    /// training fixture's held-out identities are scored without registering (and
    /// evaluating) its training heads, which `report` would leave out anyway.
    pub held_out_only: bool,
}

impl Default for RegisterConfig {
    fn default() -> Self {
        RegisterConfig {
            methods: vec!["identity".into(), "optim".into()],
            anchors: 3000,
            queries: 30000,
            anchor_seed: 4,
            fixed_anchors: false,
            target_samples: 60000,
            skinning_neighbours: 10,
            normal_ratio: 0.5,
            optim: OptimConfig::default(),
            reghead: RegheadMethodConfig::default(),
            imported: BTreeMap::new(),
            feature_channels: None,
            ground_truth: None,
            held_out_only: false,
        }
    }
}

/// `register.reghead:` — the learned method's weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegheadMethodConfig {
    /// A checkpoint written by the `train` stage (`train.publish`); the default is the
    /// small network committed with rhpipe, trained on fixture identities (see its
    /// `README.md`). Its content is part of `register`'s cache key.
    pub weights: PathBuf,
    /// `cpu` or `cuda`.
    pub device: String,
    /// K for this method; unset: the K the network was trained with (its checkpoint says).
    pub anchors: Option<usize>,
}

impl Default for RegheadMethodConfig {
    fn default() -> Self {
        RegheadMethodConfig {
            weights: PathBuf::from("stages/reghead/weights/fixture.safetensors"),
            device: "cpu".into(),
            anchors: None,
        }
    }
}

/// A registration method, as `register.methods` and the `method` column name it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Method {
    /// The neutral itself for every expression: the do-nothing baseline.
    Identity,
    /// Anchors fitted to the target by optimisation (`rhpipe_motion::optim`).
    Optim,
    /// The learned feed-forward network (`rhpipe_reghead`).
    Reghead,
    /// Predictions read from files (`register.imported`).
    Imported(String),
}

impl Method {
    /// The method a `method` column value names (any other name is an imported one).
    pub fn named(name: &str) -> Method {
        match name {
            "identity" => Method::Identity,
            "optim" => Method::Optim,
            "reghead" => Method::Reghead,
            other => Method::Imported(other.to_string()),
        }
    }

    pub fn name(&self) -> &str {
        match self {
            Method::Identity => "identity",
            Method::Optim => "optim",
            Method::Reghead => "reghead",
            Method::Imported(name) => name,
        }
    }

    /// Whether it moves anchors (and so has a rig, anchors and transforms in its rows).
    pub fn is_anchor_method(&self) -> bool {
        matches!(self, Method::Optim | Method::Reghead)
    }
}

impl RegisterConfig {
    /// `methods` parsed; an imported method must have its pattern in `imported`.
    pub fn parsed_methods(&self) -> Result<Vec<Method>, RegisterError> {
        let parse = |name: &String| match Method::named(name) {
            Method::Imported(name) if !self.imported.contains_key(&name) => Err(RegisterError::UnknownMethod(name)),
            method => Ok(method),
        };
        self.methods.iter().map(parse).collect()
    }

    fn runs(&self, method: &Method) -> bool {
        self.methods.iter().any(|m| Method::named(m) == *method)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error("register.methods names `{0}`: not `identity`, `optim`, `reghead` or a key of register.imported")]
    UnknownMethod(String),
    #[error(
        "register.held_out_only needs `reghead` in register.methods (its weights say which identities were trained on)"
    )]
    HeldOutWithoutReghead,
    #[error("register.reghead.weights: {0}")]
    Weights(#[from] rhpipe_reghead::RegHeadError),
    #[error("Embree: {0}")]
    Embree(#[from] rhpipe_render::EmbreeError),
}

pub struct Register;

pub fn output_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("identity", DataType::Utf8, false),
        Field::new("expression", DataType::Utf8, false),
        Field::new("method", DataType::Utf8, false),
        Field::new("corresponded", DataType::Boolean, false),
        Field::new("vertices", DataType::UInt32, false),
        Field::new("mesh", DataType::Binary, true),
        Field::new("anchors", table::list_of(DataType::Float32), true),
        Field::new("transforms", table::list_of(DataType::Float32), true),
        Field::new("seconds", DataType::Float64, false),
        Field::new("identity_seconds", DataType::Float64, false),
        Field::new("gt_error", DataType::Float32, true),
        Field::new("gt_error_eye", DataType::Float32, true),
        Field::new("gt_error_mouth", DataType::Float32, true),
        Field::new("trained_on", DataType::Boolean, true),
        Field::new("problem", DataType::Utf8, true),
    ]))
}

/// A row of `register`'s table as its consumers read it (the columns they use), borrowed.
pub struct Prediction<'a> {
    /// Which row it is, and its scores.
    pub score: Score<'a>,
    /// Whether the mesh is in vertex correspondence with the method's neutral.
    pub corresponded: bool,
    /// `RHM1` encoding; `None` when the method produced nothing (see `problem`).
    pub mesh: Option<&'a [u8]>,
}

/// A row's scores, as the summary and the report read them (no meshes).
pub struct Score<'a> {
    pub identity: &'a str,
    pub expression: &'a str,
    pub method: &'a str,
    /// The method's time for the whole identity.
    pub identity_seconds: f64,
    /// Mean distance to the ground truth: overall, eye, mouth (`gt_error*`; null without it).
    pub gt_error: [Option<f32>; 3],
    /// Whether a learned method was trained on this identity (null for the others).
    pub trained_on: Option<bool>,
}

/// The columns [`read_scores`] needs: a projection that skips the meshes.
pub const SCORE_COLUMNS: &[&str] = &[
    "identity",
    "expression",
    "method",
    "identity_seconds",
    "gt_error",
    "gt_error_eye",
    "gt_error_mouth",
    "trained_on",
];

/// The reader of `register`'s scores ([`SCORE_COLUMNS`] suffice).
pub fn read_scores(batches: &[RecordBatch]) -> Result<Vec<Score<'_>>, table::TableError> {
    let mut rows = Vec::new();
    for b in batches {
        let (ids, exprs, methods) = (
            column::<StringArray>(b, "identity")?,
            column::<StringArray>(b, "expression")?,
            column::<StringArray>(b, "method")?,
        );
        let seconds = column::<Float64Array>(b, "identity_seconds")?;
        let errors = [
            column::<Float32Array>(b, "gt_error")?,
            column::<Float32Array>(b, "gt_error_eye")?,
            column::<Float32Array>(b, "gt_error_mouth")?,
        ];
        let trained = column::<BooleanArray>(b, "trained_on")?;
        rows.extend((0..b.num_rows()).map(|i| Score {
            identity: ids.value(i),
            expression: exprs.value(i),
            method: methods.value(i),
            identity_seconds: seconds.value(i),
            gt_error: errors.map(|e| e.is_valid(i).then(|| e.value(i))),
            trained_on: trained.is_valid(i).then(|| trained.value(i)),
        }));
    }
    Ok(rows)
}

/// The reader of `register`'s predictions (its meshes); [`read_scores`] reads its scores.
pub fn read(batches: &[RecordBatch]) -> Result<Vec<Prediction<'_>>, table::TableError> {
    let mut rows = Vec::new();
    for b in batches {
        let (corresponded, meshes) = (column::<BooleanArray>(b, "corresponded")?, column::<BinaryArray>(b, "mesh")?);
        let scores = read_scores(std::slice::from_ref(b))?.into_iter().enumerate();
        rows.extend(scores.map(|(i, score)| Prediction {
            score,
            corresponded: corresponded.value(i),
            mesh: meshes.is_valid(i).then(|| meshes.value(i)),
        }));
    }
    Ok(rows)
}

#[derive(Default)]
struct Row {
    expression: String,
    method: String,
    corresponded: bool,
    mesh: Option<Mesh>,
    /// `mesh` as the table holds it, and its vertex count ([`Row::encoded`]).
    encoded: Option<(Vec<u8>, u32)>,
    anchors: Option<Vec<f32>>,
    transforms: Option<Vec<f32>>,
    seconds: f64,
    identity_seconds: f64,
    gt: Option<[Option<f32>; 3]>,
    trained_on: Option<bool>,
    problem: Option<String>,
}

impl Row {
    /// The row with its mesh encoded (`RHM1`) in place of the decoded one: done as each
    /// identity finishes, a shard's predictions are held at their table's size until the
    /// table is built (a decoded mesh carries the neutral's texture).
    fn encoded(mut self) -> Row {
        self.encoded = self.mesh.take().map(|m| (encode::encode(&m), m.positions.len() as u32));
        self
    }
}

/// One identity's aligned inputs.
#[derive(Default)]
pub(crate) struct Inputs {
    pub(crate) meshes: BTreeMap<String, Mesh>,
    /// The neutral's input -> canonical transform (column-major 4x4).
    pub(crate) neutral_transform: Option<[f64; 16]>,
    /// Per expression: the voxel features (8 channels) and segmentation (eye, mouth).
    pub(crate) fields: BTreeMap<String, (VoxelField, VoxelField)>,
    /// `voxelize`'s `feature_source` of the neutral: `geometry` or `latent`.
    pub(crate) feature_source: String,
    /// Per expression, the SHA-256 of the imported reconstruction file (`import`'s
    /// `sha256`): what a ground truth must have been made for.
    pub(crate) reconstructions: BTreeMap<String, String>,
}

/// Matching features per point: segmentation eye, mouth, then the chosen voxel feature
/// channels (by default albedo r, g, b: `feature_channels_of`).
fn features_at(fields: Option<&(VoxelField, VoxelField)>, points: &[Vec3], channels: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(points.len() * (2 + channels.len()));
    for p in points {
        match fields {
            Some((features, seg)) => {
                let (g, s) = (features.query(*p), seg.query(*p));
                out.extend([s[0], s[1]]);
                out.extend(channels.iter().map(|c| g[*c]));
            }
            None => out.extend(std::iter::repeat_n(0.0, 2 + channels.len())),
        }
    }
    out
}

/// The feature channels the matcher uses for an identity (see `RegisterConfig::feature_channels`).
fn feature_channels_of(config: &RegisterConfig, feature_source: &str) -> Result<Vec<usize>, String> {
    match &config.feature_channels {
        Some(channels) => match channels.iter().find(|c| **c >= 8) {
            Some(c) => Err(format!("register.feature_channels names channel {c}; the voxel features have 8 (0-7)")),
            None => Ok(channels.clone()),
        },
        None if feature_source == "latent" => Ok(Vec::new()),
        None => Ok(vec![4, 5, 6]),
    }
}

fn stream_of(identity: &str) -> u64 {
    use sha2::{Digest, Sha256};
    let digest = Sha256::digest(identity.as_bytes());
    u64::from_le_bytes([digest[0], digest[1], digest[2], digest[3], digest[4], digest[5], digest[6], digest[7]])
}

/// The neutral's `anchors` and `queries` for an identity (its own stream of `anchor_seed`).
fn rig_of(
    neutral: &Mesh,
    identity: &str,
    config: &RegisterConfig,
    anchors: usize,
    queries: usize,
    fixed_anchors: bool,
) -> Rig {
    let rig = RigConfig {
        anchors,
        queries,
        fixed_anchors,
        skinning: SkinningConfig {
            neighbours: config.skinning_neighbours,
            normal_ratio: config.normal_ratio,
            ..SkinningConfig::default()
        },
    };
    Rig::new(neutral, &rig, &mut Rng::new(config.anchor_seed, stream_of(identity)), stream_of(identity))
}

/// Reads an imported prediction; `Err` is the row's `problem`.
fn read_imported(pattern: &str, identity: &str, expression: &str) -> Result<Mesh, String> {
    let path = PathBuf::from(pattern.replace("{identity}", identity).replace("{expression}", expression));
    if !path.is_file() {
        return Err(format!("identity {identity}, expression {expression}: no prediction at {}", path.display()));
    }
    rhpipe_geometry::read_mesh(&path)
        .map(|(m, _)| m)
        .map_err(|e| format!("identity {identity}, expression {expression}: {e}"))
}

/// Per target expression, the anchor transforms of `optim` or `reghead` for one identity
/// (the rig and the per-identity set-up shared by its targets).
type AnchorRegistration<'a> = Box<dyn Fn(&str) -> Result<Vec<PivotedSimilarity>, Rejection> + Sync + 'a>;

fn anchor_method<'a>(
    method: &Method,
    config: &'a RegisterConfig,
    neutral_name: &str,
    item: &'a Item,
    inputs: &'a Inputs,
    rig: &'a Rig,
    reghead: Option<&'a rhpipe_reghead::Registrar>,
) -> Result<AnchorRegistration<'a>, Rejection> {
    let reject = |code: Code, message: String| {
        Rejection::identity(&item.identity, code, format!("identity {}: {message}", item.identity))
    };
    let target_mesh = move |e: &str| {
        inputs.meshes.get(e).ok_or_else(|| {
            Rejection::identity(
                &item.identity,
                Code::MissingMesh,
                format!("identity {}: no aligned `{e}` mesh", item.identity),
            )
        })
    };
    let stream = move |e: &str| Rng::new(config.anchor_seed, stream_of(&format!("{}/{e}", item.identity)));
    if *method == Method::Reghead {
        let Some(model) = reghead else { return Err(reject(Code::BadConfig, "reghead: no weights loaded".into())) };
        let tokens = |e: &str| inputs.fields.get(e).map(|(f, s)| TokenField::from_fields(f, s, model.segmentation()));
        let neutral_field = tokens(neutral_name)
            .ok_or_else(|| reject(Code::MissingVoxels, format!("no voxel tokens of `{neutral_name}`")))?;
        let graph = model.graph(&rig.anchors);
        return Ok(Box::new(move |e: &str| {
            target_mesh(e)?;
            let target = tokens(e).ok_or_else(|| {
                Rejection::identity(
                    &item.identity,
                    Code::MissingVoxels,
                    format!("identity {}: no voxel tokens of `{e}`", item.identity),
                )
            })?;
            // A network per target: libtorch tensors are not shared between threads (and
            // building one from the loaded weights costs microseconds).
            Ok(model.session().register(&rig.anchors, &graph, &neutral_field, &target, &mut stream(e)))
        }));
    }
    let channels = feature_channels_of(config, &inputs.feature_source).map_err(|m| reject(Code::BadConfig, m))?;
    if inputs.feature_source == "latent" && config.feature_channels.is_none() {
        tracing::warn!("identity {}: the voxel features are a TRELLIS latent: optim matches on segmentation only (name latent channels in register.feature_channels to use them)", item.identity);
    }
    let query_features = features_at(inputs.fields.get(neutral_name), &rig.queries, &channels);
    Ok(Box::new(move |e: &str| {
        let target = target_mesh(e)?;
        // Dense samples, not the vertices: a match's position is not quantised to the
        // reconstruction's vertex spacing.
        let samples = SurfaceSampler::new(target).sample(config.target_samples, &mut stream(e));
        let points: Vec<Vec3> = samples.iter().map(|p| p.position).collect();
        let normals: Vec<Vec3> = samples.iter().map(|p| p.normal).collect();
        let target_features = features_at(inputs.fields.get(e), &points, &channels);
        let source = optim::Source {
            anchors: &rig.anchors,
            queries: &rig.queries,
            query_features: &query_features,
            skinning: &rig.query_skinning,
        };
        let target_side = optim::Target { points: &points, normals: &normals, features: &target_features };
        Ok(optim::register(&source, &target_side, &config.optim).transforms)
    }))
}

/// The identity's ground truth (when configured, readable and made for these
/// reconstructions: `truth`) and where the neutral's vertices lie on it.
fn truth_of(
    config: &RegisterConfig,
    device: &rhpipe_render::Device,
    item: &Item,
    inputs: &Inputs,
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

/// Per identity, per expression: the SHA-256 of the reconstruction `import` read.
fn reconstruction_digests(
    import: &[RecordBatch],
) -> Result<BTreeMap<String, BTreeMap<String, String>>, table::TableError> {
    let mut out: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    for b in import {
        let (ids, exprs, digests) = (
            column::<StringArray>(b, "identity")?,
            column::<StringArray>(b, "expression")?,
            column::<StringArray>(b, "sha256")?,
        );
        for i in 0..b.num_rows() {
            out.entry(ids.value(i).to_string())
                .or_default()
                .insert(exprs.value(i).to_string(), digests.value(i).to_string());
        }
    }
    Ok(out)
}

/// An imported method's rows: each expression's file read (a problem recorded in its row,
/// not a rejection), scored where it shares the neutral's topology. `Err`: the method has no
/// configured pattern.
fn imported_rows(
    config: &RegisterConfig,
    name: &str,
    item: &Item,
    neutral: &Mesh,
    gt: &dyn Fn(&str, &[Vec3]) -> Option<[Option<f32>; 3]>,
) -> Result<Vec<Row>, String> {
    let pattern =
        config.imported.get(name).ok_or_else(|| RegisterError::UnknownMethod(name.to_string()).to_string())?;
    Ok(item
        .expressions
        .iter()
        .map(|e| {
            let t = Instant::now();
            let row = match read_imported(pattern, &item.identity, e) {
                Ok(mesh) => {
                    let corresponded = neutral.shares_topology_with(&mesh);
                    let error = if corresponded { gt(e, &mesh.positions) } else { None };
                    Row { corresponded, mesh: Some(mesh), gt: error, ..Row::default() }
                }
                Err(problem) => {
                    tracing::warn!("{problem}");
                    Row { problem: Some(problem), ..Row::default() }
                }
            };
            Row { expression: e.clone(), method: name.to_string(), seconds: t.elapsed().as_secs_f64(), ..row }
        })
        .collect())
}

/// Every method's rows for one identity.
fn identity_rows(
    config: &RegisterConfig,
    neutral_name: &str,
    device: &rhpipe_render::Device,
    item: &Item,
    inputs: &Inputs,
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
    for method in config.parsed_methods().map_err(|e| reject(Code::UnknownMethod, e.to_string()))? {
        let started = Instant::now();
        match &method {
            Method::Identity => {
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
            Method::Optim | Method::Reghead => {
                // The network is run on the anchor distribution it was trained on.
                let reghead = reghead.filter(|_| method == Method::Reghead);
                let (anchors, fixed_anchors) = match reghead {
                    Some(model) => (
                        config.reghead.anchors.or(model.training_anchors()).unwrap_or(config.anchors),
                        config.fixed_anchors || model.training_fixed_anchors(),
                    ),
                    None => (config.anchors, config.fixed_anchors),
                };
                // The network predicts the anchors' transforms from voxel tokens alone: the
                // dense queries (and their skinning) are `optim`'s, so `reghead` draws none
                // (they are drawn after the anchors: the anchors stay the same).
                let queries = if reghead.is_some() { 0 } else { config.queries };
                let rig = rig_of(neutral, &item.identity, config, anchors, queries, fixed_anchors);
                let anchors_flat: Vec<f32> = rig.anchors.iter().flatten().copied().collect();
                let register_to = anchor_method(&method, config, neutral_name, item, inputs, &rig, reghead)?;
                // The targets are independent (each draws from its own stream): registered in
                // parallel, collected in order — one identity alone (`bench register`, a
                // shard's last identity) keeps every core busy.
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
                for (e, (transforms, registering)) in item.expressions.iter().zip(registered) {
                    let t = Instant::now() - registering;
                    let positions = deform(&neutral.positions, &rig.vertex_skinning, &rig.anchors, &transforms);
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
                    .map_err(|message| reject(Code::UnknownMethod, message))?,
            ),
        }
        let total = started.elapsed().as_secs_f64();
        let first = rows.len() - item.expressions.len();
        rows[first..].iter_mut().for_each(|r| r.identity_seconds = total);
    }
    Ok(rows)
}

/// One identity's upstream rows, not yet decoded: [`Pending::decode`] makes its [`Inputs`]
/// when the identity is worked on, so a shard holds the decoded meshes and voxel fields of
/// the identities being registered, not all of its identities'.
#[derive(Default)]
pub(crate) struct Pending<'a> {
    identity: &'a str,
    /// (expression, its aligned mesh)
    meshes: Vec<(&'a str, MeshAt<'a>)>,
    neutral_transform: Option<[f64; 16]>,
    fields: Vec<crate::voxelize::VoxelRow<'a>>,
    feature_source: &'a str,
}

impl Pending<'_> {
    pub(crate) fn decode(&self) -> Inputs {
        let mut inputs = Inputs {
            neutral_transform: self.neutral_transform,
            feature_source: self.feature_source.to_string(),
            ..Inputs::default()
        };
        for (expression, mesh) in &self.meshes {
            // An unreadable mesh is missing (the identity's rejection says so).
            match mesh.decode() {
                Ok(mesh) => _ = inputs.meshes.insert(expression.to_string(), mesh),
                Err(e) => {
                    tracing::warn!("identity {}, expression {expression}: aligned mesh unreadable: {e}", self.identity)
                }
            }
        }
        for row in &self.fields {
            inputs.fields.insert(
                row.expression.to_string(),
                (
                    VoxelField::new(row.voxels, row.features.to_vec(), 8),
                    VoxelField::new(row.voxels, row.seg.to_vec(), 2),
                ),
            );
        }
        inputs
    }
}

/// Gathers every identity's aligned meshes (held in `align`, or `streamed`), transforms and
/// voxel rows, undecoded.
pub(crate) fn gather_inputs<'a>(
    align: &'a [RecordBatch],
    streamed: Option<&'a StreamedColumn>,
    voxelize: &'a [RecordBatch],
    neutral: &str,
) -> Result<BTreeMap<&'a str, Pending<'a>>, table::TableError> {
    let mut by_identity: BTreeMap<&str, Pending> = BTreeMap::new();
    let mut meshes = MeshAt::of_rows(align, streamed)?.into_iter();
    for b in align {
        let (ids, exprs, transforms) = (
            column::<StringArray>(b, "identity")?,
            column::<StringArray>(b, "expression")?,
            column::<ListArray>(b, "transform")?,
        );
        for (i, mesh) in (0..b.num_rows()).zip(meshes.by_ref()) {
            let pending = by_identity
                .entry(ids.value(i))
                .or_insert_with(|| Pending { identity: ids.value(i), ..Pending::default() });
            pending.meshes.extend(mesh.map(|m| (exprs.value(i), m)));
            if exprs.value(i) == neutral {
                pending.neutral_transform =
                    <[f64; 16]>::try_from(table::list_values::<Float64Type>(transforms, "transform", i)?).ok();
            }
        }
    }
    for row in crate::voxelize::read(voxelize)? {
        let Some(pending) = by_identity.get_mut(row.identity) else { continue };
        if row.expression == neutral {
            pending.feature_source = row.feature_source;
        }
        pending.fields.push(row);
    }
    Ok(by_identity)
}

/// Every identity's [`Inputs`], decoded (training and the benchmark use them all).
pub(crate) fn decoded_inputs(
    align: &[RecordBatch],
    voxelize: &[RecordBatch],
    neutral: &str,
) -> Result<BTreeMap<String, Inputs>, table::TableError> {
    Ok(gather_inputs(align, None, voxelize, neutral)?
        .into_iter()
        .map(|(identity, pending)| (identity.to_string(), pending.decode()))
        .collect())
}

fn f32_lists(rows: &[(String, Row)], pick: impl Fn(&Row) -> Option<&Vec<f32>>) -> ArrayRef {
    let mut builder = ListBuilder::new(Float32Builder::new());
    for (_, r) in rows {
        match pick(r) {
            Some(values) => {
                builder.values().append_slice(values);
                builder.append(true);
            }
            None => builder.append(false),
        }
    }
    Arc::new(builder.finish())
}

/// The network's weights when `reghead` is one of `register.methods`.
fn load_reghead(config: &RegisterConfig) -> Result<Option<rhpipe_reghead::Registrar>, RegisterError> {
    match config.runs(&Method::Reghead) {
        true => Ok(Some(rhpipe_reghead::Registrar::load(&config.reghead.weights, &config.reghead.device)?)),
        false => Ok(None),
    }
}

/// The benchmark: each anchor method of `register.methods` (`optim`, `reghead`) alone on
/// every identity, one identity at a time; (identity, method, targets, seconds) — the
/// identity's whole registration (rig, every target, the LBS of the neutral's vertices).
pub fn bench_methods(
    align: &[RecordBatch],
    voxelize: &[RecordBatch],
    config: &RegisterConfig,
    neutral: &str,
) -> Result<Vec<(String, String, usize, f64)>, String> {
    let device = rhpipe_render::Device::new("verbose=0").map_err(|e| e.to_string())?;
    let inputs = decoded_inputs(align, voxelize, neutral).map_err(|e| e.to_string())?;
    let methods: Vec<Method> =
        config.parsed_methods().map_err(|e| e.to_string())?.into_iter().filter(Method::is_anchor_method).collect();
    if methods.is_empty() {
        return Err("register.methods names neither `optim` nor `reghead`: nothing to time".into());
    }
    let reghead = load_reghead(config).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for (identity, inputs) in &inputs {
        let item = Item { identity: identity.clone(), expressions: inputs.fields.keys().cloned().collect() };
        for method in &methods {
            let config = RegisterConfig {
                methods: vec![method.name().to_string()],
                ground_truth: None,
                held_out_only: false,
                ..config.clone()
            };
            let rows =
                identity_rows(&config, neutral, &device, &item, inputs, reghead.as_ref()).map_err(|r| r.message)?;
            out.push((
                identity.clone(),
                method.name().to_string(),
                item.expressions.len().saturating_sub(1),
                rows.first().map_or(0.0, |r| r.identity_seconds),
            ));
        }
    }
    Ok(out)
}

impl Stage for Register {
    type Config = RegisterConfig;
    const NAME: &'static str = "register";
    const CODE_VERSION: u32 = 3;
    const HAS_SUMMARY: bool = true;
    const SUMMARY_COLUMNS: &'static [&'static str] = SCORE_COLUMNS;
    /// Items and voxel tokens from `voxelize`, meshes and transforms from `align`, the
    /// reconstructions' digests from `import` (what a ground truth must belong to).
    const UPSTREAM: &'static [&'static str] = &["voxelize", "align", "import"];
    const UPSTREAM_COLUMNS: &'static [(&'static str, &'static [&'static str])] =
        &[("import", &[rhpipe_engine::IDENTITY_COLUMN, rhpipe_engine::EXPRESSION_COLUMN, "sha256"])];
    /// The aligned meshes are read per identity, when it is registered (`crate::mesh_rows`).
    const UPSTREAM_STREAMED: &'static [(&'static str, &'static str)] = &[("align", "mesh")];
    const GLOBAL_PARAMS: &'static [&'static str] = &["vocabulary.neutral"];

    fn output_schema(&self) -> SchemaRef {
        output_schema()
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
        if config.runs(&Method::Reghead) {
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
        config.parsed_methods()?;
        if config.held_out_only && !config.runs(&Method::Reghead) {
            return Err(RegisterError::HeldOutWithoutReghead.into());
        }
        // The network is loaded once per shard; a missing or foreign checkpoint fails the
        // stage (a config error, not one identity's).
        let reghead = load_reghead(config)?;
        let device = rhpipe_render::Device::new("verbose=0").map_err(RegisterError::from)?;
        let pending = gather_inputs(
            ctx.upstream("align")?,
            Some(ctx.streamed("align", "mesh")?),
            ctx.upstream("voxelize")?,
            &ctx.run.vocabulary.neutral,
        )?;
        let digests = reconstruction_digests(ctx.upstream("import")?)?;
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
        let gt = |k: usize| -> ArrayRef {
            Arc::new(rows.iter().map(|(_, r)| r.gt.and_then(|g| g[k])).collect::<Float32Array>())
        };
        let columns: Vec<ArrayRef> = vec![
            table::strings(rows.iter().map(|(id, _)| Some(id.as_str()))),
            table::strings(rows.iter().map(|(_, r)| Some(r.expression.as_str()))),
            table::strings(rows.iter().map(|(_, r)| Some(r.method.as_str()))),
            Arc::new(rows.iter().map(|(_, r)| Some(r.corresponded)).collect::<BooleanArray>()),
            Arc::new(
                rows.iter()
                    .map(|(_, r)| r.encoded.as_ref().map_or(0, |(_, vertices)| *vertices))
                    .collect::<UInt32Array>(),
            ),
            table::binaries(rows.iter().map(|(_, r)| r.encoded.as_ref().map(|(bytes, _)| bytes.as_slice())))?,
            f32_lists(&rows, |r| r.anchors.as_ref()),
            f32_lists(&rows, |r| r.transforms.as_ref()),
            Arc::new(rows.iter().map(|(_, r)| r.seconds).collect::<Float64Array>()),
            Arc::new(rows.iter().map(|(_, r)| r.identity_seconds).collect::<Float64Array>()),
            gt(0),
            gt(1),
            gt(2),
            Arc::new(rows.iter().map(|(_, r)| r.trained_on).collect::<BooleanArray>()),
            table::strings(rows.iter().map(|(_, r)| r.problem.as_deref())),
        ];
        Ok(ShardOutput { table: table::batch(output_schema(), columns)?, rejections })
    }

    /// The ground-truth correspondence error per method (when the truth is configured), and
    /// the mean time per identity.
    fn summary(&self, _config: &RegisterConfig, output: &[RecordBatch]) -> Option<String> {
        let mut by_method: BTreeMap<String, ([f64; 3], [usize; 3], BTreeMap<String, f64>)> = BTreeMap::new();
        for row in read_scores(output).ok()? {
            let entry = by_method.entry(row.method.to_string()).or_default();
            entry.2.insert(row.identity.to_string(), row.identity_seconds);
            for (k, error) in row.gt_error.iter().enumerate() {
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
        Some(text)
    }
}

/// One identity's corresponded blendshapes for a method: the neutral and, in vocabulary
/// order, every other expression in the neutral's topology.
pub struct BlendshapeSet {
    pub identity: String,
    pub neutral: Mesh,
    pub targets: Vec<(String, Mesh)>,
}

impl BlendshapeSet {
    /// `v(w) = v0 + sum_t w_t (v_t - v0)`, normals recomputed. Unknown names are an error.
    pub fn blend(&self, weights: &[(String, f32)]) -> Result<Mesh, String> {
        let mut positions = self.neutral.positions.clone();
        for (name, w) in weights {
            let (_, target) = self.targets.iter().find(|(t, _)| t == name).ok_or_else(|| {
                format!(
                    "identity {} has no blendshape `{name}` (it has: {})",
                    self.identity,
                    self.targets.iter().map(|(t, _)| t.as_str()).collect::<Vec<_>>().join(", ")
                )
            })?;
            for (p, (t, v0)) in positions.iter_mut().zip(target.positions.iter().zip(&self.neutral.positions)) {
                for k in 0..3 {
                    p[k] += w * (t[k] - v0[k]);
                }
            }
        }
        Ok(self.neutral.with_positions(positions))
    }
}

/// The blendshape sets of `method` in `register`'s output (corresponded rows only),
/// identities sorted, targets in `vocabulary` order.
pub fn blendshape_sets(
    output: &[RecordBatch],
    method: &str,
    vocabulary: &rhpipe_engine::Vocabulary,
) -> Result<Vec<BlendshapeSet>, String> {
    let mut by_identity: BTreeMap<String, BTreeMap<String, Mesh>> = BTreeMap::new();
    let mut methods = std::collections::BTreeSet::new();
    for row in read(output).map_err(|e| e.to_string())? {
        let Score { identity, expression, method: row_method, .. } = row.score;
        methods.insert(row_method.to_string());
        let Some(bytes) = row.mesh.filter(|_| row_method == method && row.corresponded) else { continue };
        let mesh = encode::decode(bytes).map_err(|e| format!("identity {identity}, expression {expression}: {e}"))?;
        by_identity.entry(identity.to_string()).or_default().insert(expression.to_string(), mesh);
    }
    if !methods.contains(method) {
        return Err(format!(
            "register has no rows for method `{method}` (it has: {})",
            methods.into_iter().collect::<Vec<_>>().join(", ")
        ));
    }
    let mut sets = Vec::new();
    for (identity, mut meshes) in by_identity {
        let Some(neutral) = meshes.remove(&vocabulary.neutral) else { continue };
        let targets = vocabulary.expressions.iter().filter_map(|e| meshes.remove(e).map(|m| (e.clone(), m))).collect();
        sets.push(BlendshapeSet { identity, neutral, targets });
    }
    Ok(sets)
}

#[cfg(test)]
mod tests {

    /// A TRELLIS latent's channels are never read as colour unless named.
    #[test]
    fn the_matcher_reads_albedo_from_geometry_and_nothing_from_a_latent_by_default() {
        let mut config = RegisterConfig::default();
        assert_eq!(feature_channels_of(&config, "geometry"), Ok(vec![4, 5, 6]));
        assert_eq!(feature_channels_of(&config, "latent"), Ok(vec![]));
        config.feature_channels = Some(vec![0, 7]);
        assert_eq!(feature_channels_of(&config, "latent"), Ok(vec![0, 7]));
        config.feature_channels = Some(vec![8]);
        assert!(feature_channels_of(&config, "geometry").unwrap_err().contains("channel 8"));
    }
    use super::*;

    #[test]
    fn blending_is_linear_in_the_weights() {
        let neutral = rhpipe_geometry::shapes::icosphere([0.0; 3], 0.5, 2);
        let mut up = neutral.clone();
        up.positions.iter_mut().for_each(|p| p[1] += 0.1);
        let set =
            BlendshapeSet { identity: "x".into(), neutral: neutral.clone(), targets: vec![("up".into(), up.clone())] };
        assert_eq!(set.blend(&[]).unwrap().positions, neutral.positions);
        assert_eq!(set.blend(&[("up".into(), 1.0)]).unwrap().positions, up.positions);
        let half = set.blend(&[("up".into(), 0.5)]).unwrap();
        assert!((half.positions[0][1] - (neutral.positions[0][1] + 0.05)).abs() < 1e-6);
        assert!(set.blend(&[("down".into(), 1.0)]).unwrap_err().contains("no blendshape `down`"));
    }
}
