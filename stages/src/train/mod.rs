//! Stage `train` (global): trains the RegHead network (`rhpipe_reghead`) on the training
//! identities' aligned meshes and voxel tokens, without their correspondence (paper Sec.
//! 3.4): the fixture's ground truth is never trained on (the learning curve,
//! `validation.rs`, scores held-out identities against it). Cached like every stage — its key covers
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
//! | surface | float64, null | L_surface (null unless `train.lambda_surface` > 0) |
//! | seconds | float64 | wall time of the step (measured) |
//! | prepare_seconds, forward_seconds, splat_seconds, backward_seconds, optimiser_seconds | float64 | where it went (measured): the rig and target samples, the network and skinning, the splats and losses, backpropagation, AdamW |
//! | validation_gt_error, validation_psnr, validation_chamfer, validation_depth_error | float64, null | the learning curve (`train.validation`, null on the steps it does not score): the held-out identities registered as `reghead` would, their mean GT error (null without `train.validation.ground_truth`), PSNR, visible Chamfer and depth error in a few evaluation views |
//! | weights | binary (null but on the last row) | the trained network: a safetensors file (parameters + `__meta__`), what `register.reghead.weights` reads |

mod curve;
mod data;
mod glyphs;
mod registration_loss;
// Scored only by the network's training loop (a build without `torch` stops before).
#[cfg_attr(not(feature = "torch"), allow(dead_code))]
mod validation;

use crate::align::Align;
use crate::import::Import;
use crate::mesh_rows::{MeshReadError, MESH};
use crate::register::{gather_inputs, reconstruction_digests};
use crate::table;
use crate::voxelize::Voxelize;
use data::{data_digest, CachedSet};
pub use registration_loss::{registration_losses, RegistrationLoss};
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::{Item, RunContext, ShardContext, ShardOutput, Stage, StageError, StageKind};
use rhpipe_reghead::training_set::TrainingSet;
use rhpipe_reghead::TrainConfig;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use validation::Validation;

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
    #[error(transparent)]
    Streamed(#[from] rhpipe_engine::UndeclaredStreamed),
    #[error(transparent)]
    Mesh(#[from] UnreadableMesh),
    #[error("train.validation: {0}")]
    Validation(String),
    #[error("train.init {path}: {source}")]
    Init { path: PathBuf, source: std::io::Error },
    /// What `rhpipe bench loss` needs of an identity and did not find.
    #[error("bench loss: identity {identity}: {what}")]
    LossInput { identity: String, what: String },
    #[error("train.validation: Embree: {0}")]
    Render(#[from] rhpipe_render::EmbreeError),
    #[error("train.validation: {0}")]
    Lpips(#[from] rhpipe_lpips::LpipsError),
}

/// An aligned mesh `train` could not read from the cache.
#[derive(Debug, thiserror::Error)]
#[error("identity {identity}, expression {expression}: aligned mesh: {source}")]
pub struct UnreadableMesh {
    pub identity: String,
    pub expression: String,
    pub source: MeshReadError,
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
        /// Null when L_surface is off.
        pub surface: Option<f64>,
        pub seconds: f64,
        /// Where the step's time went (measured, `rhpipe_reghead::training::StepPhases`).
        pub prepare_seconds: f64,
        pub forward_seconds: f64,
        pub splat_seconds: f64,
        pub backward_seconds: f64,
        pub optimiser_seconds: f64,
        /// The learning curve's scores after the step, on the steps `train.validation`
        /// scores (`rhpipe_reghead::ValidationScores`).
        pub validation_gt_error: Option<f64>,
        pub validation_psnr: Option<f64>,
        pub validation_chamfer: Option<f64>,
        pub validation_depth_error: Option<f64>,
        /// The published weights (safetensors), on the last step's row.
        pub weights: Option<&'a [u8]>,
    }
}

impl TrainStep<'_> {
    /// The step's learning-curve scores, where it was scored.
    fn validation(&self) -> Option<rhpipe_reghead::ValidationScores> {
        let s = [self.validation_gt_error, self.validation_psnr, self.validation_chamfer, self.validation_depth_error];
        s.iter().any(Option::is_some).then_some(rhpipe_reghead::ValidationScores {
            gt_error: s[0],
            psnr: s[1],
            chamfer: s[2],
            depth_error: s[3],
        })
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
    /// 2: the phase columns; 3: the learning curve's.
    const CODE_VERSION: u32 = 4;
    /// `import` for the reconstructions' digests, which the learning curve's ground truth
    /// must have been made for.
    const UPSTREAM: &'static [&'static str] = &[Voxelize::NAME, Align::NAME, Import::NAME];
    /// Of `import` its digests only (its meshes are the largest table upstream), of `align`
    /// the transforms beside the streamed meshes.
    const UPSTREAM_COLUMNS: &'static [(&'static str, &'static [&'static str])] = &[
        (Import::NAME, crate::import::ImportedDigest::COLUMNS),
        (Align::NAME, crate::align::AlignedTransform::COLUMNS),
    ];
    /// The aligned meshes are read when a step picks their identity (9.3 GB held for 203
    /// identities otherwise).
    const UPSTREAM_STREAMED: &'static [(&'static str, &'static str)] = &[(Align::NAME, MESH)];
    const KIND: StageKind = StageKind::Global;
    /// Hours of work that only `stage=train` asks for; `register` reads weights files.
    const RUNS_BY_DEFAULT: bool = false;
    const HAS_SUMMARY: bool = true;
    const GLOBAL_PARAMS: &'static [&'static str] = &["vocabulary.neutral"];

    fn output_schema(&self) -> SchemaRef {
        TrainStep::schema()
    }

    fn input_files(&self, _ctx: &RunContext, config: &TrainConfig) -> Result<Vec<PathBuf>, StageError> {
        Ok(config.splits.iter().chain(&config.init).cloned().collect())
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
        let meshes = ctx.streamed(Align::NAME, MESH).map_err(TrainError::from)?;
        let (digest, unreadable) = data_digest(align, meshes, voxelize, &wanted)?;
        let pending = gather_inputs(align, Some(meshes), voxelize, neutral)?;
        let digests = reconstruction_digests(ctx.upstream(Import::NAME)?)?;
        let validation = Validation::new(&config.validation, items, &identities, &pending, &digests, neutral)?;
        let set = CachedSet::new(&identities, pending, &unreadable, neutral, config.model.segmentation)?;
        if set.is_empty() {
            return Err(TrainError::NoIdentities { available: identities.len() }.into());
        }
        let steps = run(config, &set, digest, validation.as_ref())?;
        ctx.tick(items.len() as u64);
        Ok(ShardOutput { table: steps, rejections: Vec::new() })
    }

    fn summary(&self, config: &TrainConfig, output: &[RecordBatch]) -> Option<String> {
        let mut last = None;
        let (mut curve, mut validation) = (Vec::new(), Vec::new());
        let steps = TrainStep::read(output).ok()?;
        let total: f64 = steps.iter().map(|r| r.seconds).sum();
        for row in &steps {
            curve.push((row.step, row.loss));
            if let Some(scores) = row.validation() {
                validation.push((row.step, scores));
            }
            if let Some(weights) = row.weights {
                last = Some((row.step, row.loss, total, weights.to_vec()));
            }
        }
        let (step, loss, seconds, weights) = last?;
        let published = match &config.publish {
            Some(path) => match curve::publish(path, &weights, &curve, &validation) {
                Ok(()) => format!(
                    "weights: {} (use register.reghead.weights={}); loss curve: {}{}",
                    path.display(),
                    path.display(),
                    path.with_extension("loss.png").display(),
                    match validation.is_empty() {
                        true => String::new(),
                        false => format!("; learning curve: {}", path.with_extension("validation.png").display()),
                    }
                ),
                Err(e) => format!("could not write the weights to {}: {e}", path.display()),
            },
            None => "weights: in the cache (set train.publish=FILE to write them out)".to_string(),
        };
        let scored = validation.last().map(|(at, s)| {
            let show = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.5}"));
            format!(
                "\nheld-out at step {at}: GT error {}, PSNR {}, CD {}, D-Err {}",
                show(s.gt_error),
                show(s.psnr),
                show(s.chamfer),
                show(s.depth_error)
            )
        });
        Some(format!(
            "{step} steps, final loss {loss:.5}, {:.2} steps/s{}\n{published}",
            f64::from(step) / seconds.max(1e-9),
            scored.unwrap_or_default()
        ))
    }
}

#[cfg(feature = "torch")]
fn run(
    config: &TrainConfig,
    set: &CachedSet,
    digest: String,
    validation: Option<&Validation>,
) -> Result<RecordBatch, TrainError> {
    use rhpipe_reghead::training::{checkpoint_path, Trainer};
    let device = rhpipe_reghead::training::device(&config.device)?;
    let names: Vec<String> = (0..set.len()).map(|i| set.name(i).to_string()).collect();
    // What shapes the result: the config but where it is kept, how often, and how long (a
    // step's draws depend on its number only, so a longer run continues a shorter one).
    let shaping = TrainConfig {
        device: String::new(),
        checkpoint_every: 0,
        work_dir: PathBuf::new(),
        publish: None,
        steps: 0,
        validation: rhpipe_reghead::ValidationConfig::default(),
        ..config.clone()
    };
    // Where the run starts from, by content (`train.init`; nothing for the seed's network).
    let start = match &config.init {
        Some(path) => {
            let bytes = std::fs::read(path).map_err(|source| TrainError::Init { path: path.clone(), source })?;
            format!("|{}", blake3::hash(&bytes).to_hex())
        }
        None => String::new(),
    };
    let shaping = serde_json::to_string(&shaping).unwrap_or_default();
    let fingerprint =
        blake3::hash(format!("{shaping}|{}|{digest}{start}", names.join(",")).as_bytes()).to_hex()[..16].to_string();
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
    trainer.train(set, config.steps, |trainer, record| -> Result<(), TrainError> {
        bar.set_position(record.step as u64);
        let lpips = [("lpips", record.lpips), ("surface", record.surface)]
            .iter()
            .filter_map(|(name, term)| term.map(|t| format!(" {name} {t:.6}")))
            .collect::<String>();
        bar.set_message(format!(
            "loss {:.5} (rgb {:.5} seg {:.5} coarse {:.6}{lpips})  {:.2} steps/s",
            record.loss,
            record.rgb,
            record.seg,
            record.coarse,
            1.0 / record.seconds.max(1e-9)
        ));
        if let Some(validation) = validation {
            if record.step % config.validation.every.max(1) == 0 || record.step == config.steps {
                // The network so far, as `register` would load it.
                let weights = path.with_file_name("validation.safetensors");
                rhpipe_reghead::params::save(&weights, &trainer.model.params, None, &trainer.published_meta())?;
                let scores = validation.score(&weights)?;
                tracing::info!("train: step {}: held-out {scores:?}", record.step);
                if let Some(last) = trainer.curve.last_mut() {
                    last.validation = Some(scores);
                }
            }
        }
        if record.step % config.checkpoint_every.max(1) == 0 || record.step == config.steps {
            trainer.checkpoint(&path)?;
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    // The published weights: parameters and meta, no optimiser moments.
    let weights_path = path.with_file_name("weights.safetensors");
    rhpipe_reghead::params::save(&weights_path, &trainer.model.params, None, &trainer.published_meta())?;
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
            surface: r.surface,
            seconds: r.seconds,
            prepare_seconds: r.phases.prepare,
            forward_seconds: r.phases.forward,
            splat_seconds: r.phases.splats,
            backward_seconds: r.phases.backward,
            optimiser_seconds: r.phases.optimiser,
            validation_gt_error: r.validation.and_then(|v| v.gt_error),
            validation_psnr: r.validation.and_then(|v| v.psnr),
            validation_chamfer: r.validation.and_then(|v| v.chamfer),
            validation_depth_error: r.validation.and_then(|v| v.depth_error),
            weights: (i == last).then_some(weights.as_slice()),
        })
        .collect();
    Ok(TrainStep::write(&rows)?)
}

#[cfg(not(feature = "torch"))]
fn run(_: &TrainConfig, _: &CachedSet, _: String, _: Option<&Validation>) -> Result<RecordBatch, TrainError> {
    Err(rhpipe_reghead::RegHeadError::Unavailable(rhpipe_reghead::UNAVAILABLE).into())
}
