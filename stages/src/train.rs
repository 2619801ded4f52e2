//! Stage `train` (global): trains the RegHead network (`rhpipe_reghead`) on the training
//! identities' aligned meshes and voxel tokens, without their correspondence (paper Sec.
//! 3.4): the fixture's ground truth is never read. Cached like every stage — its key covers
//! `train:` and the upstream tables — and resumable: every `train.checkpoint_every` steps
//! the weights and the optimiser's moments go atomically to
//! `<train.work_dir>/<fingerprint>/checkpoint.safetensors` (the fingerprint: the config
//! that shapes training, the identities and a digest of their data), and a killed run
//! started again continues from there to the same result.
//!
//! Training identities: those whose `split` is `train` in `train.splits` (JSON lines with
//! `identity` and `split`, e.g. the release's `metadata/webdataset_samples.jsonl`), else a
//! hash split keeping `1 - train.test_fraction`; never those in `train.held_out`.
//!
//! Output schema (one row per step; the last carries the weights):
//!
//! | column | type | meaning |
//! |---|---|---|
//! | identity | utf8 | `train` (the stage's one item) |
//! | step | uint32 | optimiser step (from 1) |
//! | loss, rgb, seg, coarse | float64 | the step's total loss and its terms (means over its targets) |
//! | lpips | float64, null | the LPIPS term (null unless `train.lpips_weights` is set) |
//! | seconds | float64 | wall time of the step (measured) |
//! | prepare_seconds, forward_seconds, splat_seconds, backward_seconds, optimiser_seconds | float64 | where it went (measured): the rig and target samples, the network and skinning, the splats and losses, backpropagation, AdamW |
//! | weights | binary (null but on the last row) | the trained network: a safetensors file (parameters + `__meta__`), what `register.reghead.weights` reads |

use crate::align::Align;
use crate::register::{decoded_inputs, RegistrationInputs};
use crate::table;
use crate::voxelize::Voxelize;
use rhpipe_engine::arrow::datatypes::{SchemaRef, ToByteSlice};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::{Item, RunContext, ShardContext, ShardOutput, Stage, StageError, StageKind};
use rhpipe_reghead::TrainConfig;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

pub struct Train;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("train.splits {path}: {message}")]
    Splits { path: String, message: String },
    #[error("train: no training identities (of {available} reaching `voxelize`, after the split and train.held_out)")]
    NoIdentities { available: usize },
    #[error("train: identity {identity}: the voxel features are `{features}`; the splats' colours are the albedo channels of voxelize.features=geometry")]
    NotGeometry { identity: String, features: String },
    #[error("{0}")]
    Model(#[from] rhpipe_reghead::RegHeadError),
    #[error(transparent)]
    Table(#[from] table::TableError),
}

crate::table_row! {
    /// A row of `train`'s table (the module's schema): one training step.
    pub struct TrainStep<'a> {
        /// `train`.
        pub identity: &'a str,
        pub step: u32,
        pub loss: f64,
        pub rgb: f64,
        pub seg: f64,
        pub coarse: f64,
        /// Null when the LPIPS term is off.
        pub lpips: Option<f64>,
        pub seconds: f64,
        /// Where the step's time went (measured, `rhpipe_reghead::training::StepPhases`).
        pub prepare_seconds: f64,
        pub forward_seconds: f64,
        pub splat_seconds: f64,
        pub backward_seconds: f64,
        pub optimiser_seconds: f64,
        /// The published weights (safetensors), on the last step's row.
        pub weights: Option<&'a [u8]>,
    }
}

/// The split of each identity named in a JSON-lines file (`identity`, `split` per line).
fn read_splits(path: &std::path::Path) -> Result<BTreeMap<String, String>, TrainError> {
    let bad = |message: String| TrainError::Splits { path: path.display().to_string(), message };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let mut splits = BTreeMap::new();
    for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let row: serde_json::Value = serde_json::from_str(line).map_err(|e| bad(format!("line {}: {e}", n + 1)))?;
        let field = |k: &str| {
            row.get(k)
                .and_then(|v| v.as_str())
                .map(str::to_string)
                .ok_or_else(|| bad(format!("line {}: no string `{k}`", n + 1)))
        };
        splits.insert(field("identity")?, field("split")?);
    }
    Ok(splits)
}

/// The training identities among `available`, sorted.
pub fn training_identities(
    config: &TrainConfig,
    available: impl Iterator<Item = String>,
) -> Result<Vec<String>, TrainError> {
    let splits = config.splits.as_deref().map(read_splits).transpose()?;
    let held_out: BTreeSet<&String> = config.held_out.iter().collect();
    let mut chosen: Vec<String> = available
        .filter(|id| !held_out.contains(id))
        .filter(|id| match &splits {
            Some(s) => s.get(id).is_some_and(|split| split == "train"),
            None => {
                let h = blake3::hash(format!("{}/{id}", config.seed).as_bytes());
                let unit = u64::from_le_bytes(h.as_bytes()[..8].try_into().unwrap_or([0; 8])) as f64 / u64::MAX as f64;
                unit >= config.test_fraction
            }
        })
        .collect();
    chosen.sort();
    chosen.dedup();
    if let Some(max) = config.max_identities {
        chosen.truncate(max);
    }
    Ok(chosen)
}

impl Stage for Train {
    type Config = TrainConfig;
    const NAME: &'static str = "train";
    /// 2: the phase columns.
    const CODE_VERSION: u32 = 2;
    const UPSTREAM: &'static [&'static str] = &[Voxelize::NAME, Align::NAME];
    const KIND: StageKind = StageKind::Global;
    /// Hours of work that only `stage=train` asks for; `register` reads weights files.
    const RUNS_BY_DEFAULT: bool = false;
    const HAS_SUMMARY: bool = true;
    const GLOBAL_PARAMS: &'static [&'static str] = &["vocabulary.neutral"];

    fn output_schema(&self) -> SchemaRef {
        TrainStep::schema()
    }

    fn input_files(&self, _ctx: &RunContext, config: &TrainConfig) -> Result<Vec<PathBuf>, StageError> {
        Ok(config.splits.iter().cloned().collect())
    }

    fn run_shard(&self, ctx: &ShardContext, config: &TrainConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        if !rhpipe_reghead::AVAILABLE {
            return Err(rhpipe_reghead::RegHeadError::Unavailable(rhpipe_reghead::UNAVAILABLE).into());
        }
        let neutral = &ctx.run.vocabulary.neutral;
        let identities = training_identities(config, items.iter().map(|i| i.identity.clone()))?;
        if identities.is_empty() {
            return Err(TrainError::NoIdentities { available: items.len() }.into());
        }
        let wanted: BTreeSet<&str> = identities.iter().map(String::as_str).collect();
        let (align, voxelize) = (ctx.upstream(Align::NAME)?, ctx.upstream(Voxelize::NAME)?);
        let digest = data_digest(align, voxelize, &wanted)?;
        let inputs = decoded_inputs(align, voxelize, neutral)?;
        let steps = run(config, identities, digest, inputs, neutral)?;
        ctx.tick(items.len() as u64);
        Ok(ShardOutput { table: steps, rejections: Vec::new() })
    }

    fn summary(&self, config: &TrainConfig, output: &[RecordBatch]) -> Option<String> {
        let mut last = None;
        let mut curve = Vec::new();
        let steps = TrainStep::read(output).ok()?;
        let total: f64 = steps.iter().map(|r| r.seconds).sum();
        for row in &steps {
            curve.push((row.step, row.loss));
            if let Some(weights) = row.weights {
                last = Some((row.step, row.loss, total, weights.to_vec()));
            }
        }
        let (step, loss, seconds, weights) = last?;
        let published = match &config.publish {
            Some(path) => match publish(path, &weights, &curve) {
                Ok(()) => format!(
                    "weights: {} (use register.reghead.weights={}); loss curve: {}",
                    path.display(),
                    path.display(),
                    path.with_extension("loss.png").display()
                ),
                Err(e) => format!("could not write the weights to {}: {e}", path.display()),
            },
            None => "weights: in the cache (set train.publish=FILE to write them out)".to_string(),
        };
        Some(format!(
            "{step} steps, final loss {loss:.5}, {:.2} steps/s\n{published}",
            f64::from(step) / seconds.max(1e-9)
        ))
    }
}

/// The weights, and beside them the loss curve as `<name>.loss.csv` and a plot
/// `<name>.loss.png` (each loss, and its 25-step running mean in black).
fn publish(path: &std::path::Path, weights: &[u8], curve: &[(u32, f64)]) -> Result<(), rhpipe_engine::EngineError> {
    rhpipe_engine::store::write_atomic(path, weights)?;
    let csv: String =
        std::iter::once("step,loss\n".to_string()).chain(curve.iter().map(|(s, l)| format!("{s},{l}\n"))).collect();
    rhpipe_engine::store::write_atomic(&path.with_extension("loss.csv"), csv.as_bytes())?;
    let (w, h, margin) = (640u32, 360u32, 30u32);
    let mut image = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let top = curve.iter().map(|c| c.1).fold(0.0f64, f64::max).max(1e-12);
    let last = curve.last().map_or(1, |c| c.0).max(1);
    let at = |step: u32, loss: f64| -> (u32, u32) {
        let x = margin + ((w - 2 * margin) as f64 * f64::from(step) / f64::from(last)) as u32;
        let y = h - margin - ((h - 2 * margin) as f64 * (loss / top).clamp(0.0, 1.0)) as u32;
        (x.min(w - 1), y.min(h - 1))
    };
    for x in margin..w - margin {
        image.put_pixel(x, h - margin, image::Rgb([0, 0, 0]));
    }
    for y in margin..h - margin {
        image.put_pixel(margin, y, image::Rgb([0, 0, 0]));
    }
    for (step, loss) in curve {
        let (x, y) = at(*step, *loss);
        image.put_pixel(x, y, image::Rgb([120, 160, 230]));
    }
    for i in 0..curve.len() {
        let window = &curve[i.saturating_sub(24)..=i];
        let (x, y) = at(curve[i].0, window.iter().map(|c| c.1).sum::<f64>() / window.len() as f64);
        for dy in 0..2 {
            image.put_pixel(x, (y + dy).min(h - 1), image::Rgb([0, 0, 0]));
        }
    }
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(image)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| rhpipe_engine::EngineError::Io {
            path: path.with_extension("loss.png"),
            source: std::io::Error::other(e.to_string()),
        })?;
    rhpipe_engine::store::write_atomic(&path.with_extension("loss.png"), &png)
}

/// BLAKE3 of the training identities' meshes and voxel tokens: a resumed run must train on
/// the same data as the one it continues.
fn data_digest(
    align: &[RecordBatch],
    voxelize: &[RecordBatch],
    wanted: &BTreeSet<&str>,
) -> Result<String, table::TableError> {
    let mut hasher = blake3::Hasher::new();
    for row in crate::align::AlignedMesh::read(align)?.iter().filter(|r| wanted.contains(r.identity)) {
        hasher.update(row.mesh);
    }
    // Per batch, the voxels of its rows, then their features, then their regions.
    for batch in voxelize {
        let rows = crate::voxelize::VoxelRow::read(std::slice::from_ref(batch))?;
        let rows: Vec<_> = rows.iter().filter(|r| wanted.contains(r.identity)).collect();
        // The values' bytes as Arrow stores them (no copy).
        rows.iter().for_each(|r| {
            hasher.update(r.voxels.to_byte_slice());
        });
        rows.iter().for_each(|r| {
            hasher.update(r.features.to_byte_slice());
        });
        rows.iter().for_each(|r| {
            hasher.update(r.seg.to_byte_slice());
        });
    }
    Ok(hasher.finalize().to_hex()[..16].to_string())
}

#[cfg(feature = "torch")]
fn run(
    config: &TrainConfig,
    identities: Vec<String>,
    digest: String,
    mut inputs: BTreeMap<String, RegistrationInputs>,
    neutral: &str,
) -> Result<RecordBatch, TrainError> {
    use rhpipe_reghead::neighbourhood::TokenField;
    use rhpipe_reghead::training::{checkpoint_path, IdentityData, Trainer};
    let device = rhpipe_reghead::training::device(&config.device)?;
    let mut set = Vec::new();
    for id in &identities {
        let Some(mut data) = inputs.remove(id) else { continue };
        if data.feature_source != "geometry" {
            return Err(TrainError::NotGeometry { identity: id.clone(), features: data.feature_source });
        }
        let tokens = |fields: &(rhpipe_geometry::voxel::VoxelField, rhpipe_geometry::voxel::VoxelField)| {
            TokenField::from_fields(&fields.0, &fields.1, config.model.segmentation)
        };
        let (Some(neutral_mesh), Some(neutral_fields)) = (data.meshes.remove(neutral), data.fields.get(neutral)) else {
            continue;
        };
        let neutral_field = tokens(neutral_fields);
        let targets = data
            .meshes
            .into_iter()
            .filter_map(|(e, mesh)| data.fields.get(&e).map(|f| (e, mesh, tokens(f))))
            .collect::<Vec<_>>();
        if !targets.is_empty() {
            set.push(IdentityData { identity: id.clone(), neutral: neutral_mesh, neutral_field, targets });
        }
    }
    if set.is_empty() {
        return Err(TrainError::NoIdentities { available: identities.len() });
    }
    let names: Vec<String> = set.iter().map(|d| d.identity.clone()).collect();
    // What shapes the result: the config but where it is kept, how often, and how long (a
    // step's draws depend on its number only, so a longer run continues a shorter one).
    let shaping = TrainConfig {
        device: String::new(),
        checkpoint_every: 0,
        work_dir: PathBuf::new(),
        publish: None,
        steps: 0,
        ..config.clone()
    };
    let fingerprint = blake3::hash(
        format!("{}|{}|{digest}", serde_json::to_string(&shaping).unwrap_or_default(), names.join(",")).as_bytes(),
    )
    .to_hex()[..16]
        .to_string();
    let path = checkpoint_path(&config.work_dir, &fingerprint);
    let mut trainer = Trainer::new(config, names, fingerprint, &path, device)?;
    tracing::info!(
        "train: {} identities, {} parameters, steps {}..{}, checkpoints in {}",
        set.len(),
        trainer.model.params.count(),
        trainer.step_count(),
        config.steps,
        path.display()
    );
    let bar = indicatif::ProgressBar::new(config.steps as u64).with_position(trainer.step_count() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("train {bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    while trainer.step_count() < config.steps {
        let record = trainer.step(&set)?;
        bar.set_position(record.step as u64);
        let lpips = record.lpips.map(|l| format!(" lpips {l:.5}")).unwrap_or_default();
        bar.set_message(format!(
            "loss {:.5} (rgb {:.5} seg {:.5} coarse {:.6}{lpips})  {:.2} steps/s",
            record.loss,
            record.rgb,
            record.seg,
            record.coarse,
            1.0 / record.seconds.max(1e-9)
        ));
        if record.step % config.checkpoint_every.max(1) == 0 || record.step == config.steps {
            trainer.checkpoint(&path)?;
        }
    }
    bar.finish_and_clear();
    // The published weights: parameters and meta, no optimiser moments.
    let weights_path = path.with_file_name("weights.safetensors");
    rhpipe_reghead::params::save(&weights_path, &trainer.model.params, None, &trainer.meta())?;
    let weights = std::fs::read(&weights_path).map_err(|e| rhpipe_reghead::RegHeadError::Checkpoint {
        path: weights_path.display().to_string(),
        message: e.to_string(),
    })?;
    let curve = &trainer.curve;
    let last = curve.len().saturating_sub(1);
    let rows: Vec<TrainStep> = curve
        .iter()
        .enumerate()
        .map(|(i, r)| TrainStep {
            identity: "train",
            step: r.step as u32,
            loss: r.loss,
            rgb: r.rgb,
            seg: r.seg,
            coarse: r.coarse,
            lpips: r.lpips,
            seconds: r.seconds,
            prepare_seconds: r.phases.prepare,
            forward_seconds: r.phases.forward,
            splat_seconds: r.phases.splats,
            backward_seconds: r.phases.backward,
            optimiser_seconds: r.phases.optimiser,
            weights: (i == last).then_some(weights.as_slice()),
        })
        .collect();
    Ok(TrainStep::write(&rows)?)
}

#[cfg(not(feature = "torch"))]
fn run(
    _: &TrainConfig,
    _: Vec<String>,
    _: String,
    _: BTreeMap<String, RegistrationInputs>,
    _: &str,
) -> Result<RecordBatch, TrainError> {
    Err(rhpipe_reghead::RegHeadError::Unavailable(rhpipe_reghead::UNAVAILABLE).into())
}
