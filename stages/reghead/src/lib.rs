//! RegHead's learned feed-forward registration (paper Sec. 3.3-3.4, 4.1).
//!
//! - [`config`]: the architecture and the ablation switches of Table 2.
//! - [`neighbourhood`]: voxel token fields, global-token draws, the structured stencil
//!   (and the k-NN ablation) — plain Rust.
//! - `network` (feature `torch`): anchor / global / neighbour tokens, the global matcher,
//!   the structured local matcher, the anchor-graph self-attention, the transforms.
//! - `splat` (feature `torch`): the differentiable point-splat renderer of L_rend.
//! - `training` (feature `torch`): the losses, the steps, checkpoints that resume.
//! - `params` (feature `torch`): parameters, AdamW, safetensors checkpoints.
//!
//! Built without the `torch` feature, [`AVAILABLE`] is false and the pipeline's `train`
//! stage and `reghead` method say so instead of running.

// On tch tensors `a = a + b` makes a new tensor while `a += b` is an in-place `add_`, which
// autograd refuses on a tensor saved for the backward pass: the loss sums keep the first form.
#![allow(clippy::assign_op_pattern)]

pub mod checkpoint;
pub mod config;
#[cfg(feature = "torch")]
pub mod loss;
pub mod neighbourhood;
#[cfg(feature = "torch")]
pub mod network;
#[cfg(feature = "torch")]
pub mod params;
pub mod registrar;
#[cfg(feature = "torch")]
pub mod splat;
#[cfg(feature = "torch")]
pub mod training;
pub mod training_set;

pub use checkpoint::{read_meta, CheckpointMeta};
pub use config::{ModelConfig, Neighbourhood};
pub use registrar::Registrar;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Whether this build has the network (the `torch` feature).
pub const AVAILABLE: bool = cfg!(feature = "torch");

/// What a binary without the network says.
pub const UNAVAILABLE: &str = "this rhpipe was built without the `torch` feature (cargo build --no-default-features): the RegHead network needs libtorch; rebuild with default features";

#[derive(Debug, thiserror::Error)]
pub enum RegHeadError {
    #[error("RegHead checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("train.model: global_matcher and local_matcher are both false, so the network predicts the identity for every target and no loss depends on its parameters: nothing to train (turn one on)")]
    NothingToTrain,
    #[error("training diverged at step {step}: loss {loss}")]
    Diverged { step: usize, loss: f64 },
    #[error("train.device=cuda, but this libtorch sees no CUDA device (install the CUDA torch wheel on a GPU node, or use train.device=cpu)")]
    NoCuda,
    #[error("{0}")]
    Unavailable(&'static str),
    #[error("device `{0}`: expected cpu or cuda")]
    UnknownDevice(String),
    #[cfg(feature = "torch")]
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("train.lpips_weights: {0}")]
    Lpips(#[from] rhpipe_lpips::LpipsError),
    /// A training identity's data could not be read (the set's own error says which).
    #[error("training data: {0}")]
    Data(Box<dyn std::error::Error + Send + Sync>),
}

/// `train:` config section — the paper's recipe (Sec. 4.1) at a size these 2 CPU cores
/// train in an hour; on a GPU raise `anchors` / `queries` / `image_size` to the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub model: ModelConfig,
    /// Optimiser steps (one identity each).
    pub steps: usize,
    /// AdamW learning rate. The paper's 1e-4 is for 2000 epochs of 10k identities on 32
    /// GPUs; the committed CPU run uses 1e-3, decayed (`decay`), so that 20,000 steps move
    /// at all (no learning-rate sweep is recorded).
    pub learning_rate: f64,
    /// How the learning rate falls over the run: null (constant) or `{steps, floor}`, a
    /// cosine from `learning_rate` down to `learning_rate * floor` at step `steps`, flat
    /// afterwards ([`DecayConfig`]).
    pub decay: Option<DecayConfig>,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// Targets per step ("randomly selecting three target expressions").
    pub targets_per_step: usize,
    /// K and N of the training rig, re-drawn every step (the paper: 3000, 30000; 1000 and
    /// 6000 here so that a step takes a fifth of a second on 2 CPU cores). `register` draws
    /// its own K (`register.anchors`, 3000) from the same distribution (the paper: "at test
    /// time we sample anchors from the same distribution").
    pub anchors: usize,
    pub queries: usize,
    /// The fixed-anchors ablation (the same layout every step).
    pub fixed_anchors: bool,
    /// Points sampled on each target for the splats (and the coarse Chamfer's subsample).
    /// Keep it equal to `queries`: a splat's width is its point's spacing, so a denser
    /// prediction than target covers the image differently and L_rend pulls the surface out
    /// of shape (a fine-tune at N = 30,000 against 6000 target points fell from 26.1 to
    /// 20.4 dB held-out PSNR in 1000 steps; `train` warns when they differ).
    pub target_points: usize,
    /// Random cameras per target and their image side, pixels.
    pub views: usize,
    pub image_size: usize,
    /// λ_seg: the weight of the segmentation splats' L2 in L_rend (the RGB L2's is 1).
    pub lambda_seg: f64,
    /// λ_coarse: the weight of L_coarse, the Chamfer distance of the coarsely moved anchors
    /// to the target's points.
    pub lambda_coarse: f64,
    /// LPIPS weights (a safetensors file: `scripts/setup.sh` writes the real ones to
    /// `.tools/lpips/alex-v0.1.safetensors`; the paper's "feature loss (LPIPS) on RGB
    /// rendering"): with them L_rend gains `lambda_lpips * LPIPS(splatted prediction,
    /// splatted target)` per view. None (the default): the term is off, as it was for the
    /// committed weights.
    pub lpips_weights: Option<PathBuf>,
    /// λ_lpips. The paper gives no value; 0.1 keeps the term below the RGB L2's scale at
    /// the start of training (LPIPS of two 64² splats of one head is ~0.1-0.3).
    pub lambda_lpips: f64,
    /// λ_surface (rhpipe's, not the paper's): the weight of L_surface, the Chamfer distance
    /// of the deformed queries to the target's surface samples (`loss.rs`), a term that sees
    /// the surface where 64² splats do not. 0 (the default): off, the paper's loss; the
    /// committed weights used 10 (`manifests/train-fixture.yaml`), then 100 for their last
    /// 2000 steps (held-out CD and depth error −12%, −14%: `stages/reghead/weights/`).
    pub lambda_surface: f64,
    /// How L_surface measures a deformed query's distance to the target ([`SurfaceDistance`]):
    /// `point` (the default; the committed weights' first 20,000 steps) or `plane` (their
    /// 3000-step fine-tune: BENCHMARKS.md).
    pub surface_distance: SurfaceDistance,
    /// Start from these weights (a checkpoint or published weights of the same `model`)
    /// instead of the seed's initialisation: a fine-tune, with a fresh optimiser and its own
    /// step count and decay. Its content is part of the run's fingerprint.
    pub init: Option<PathBuf>,
    /// Seed of the initialisation and of every step's draws.
    pub seed: u64,
    /// `cpu` or `cuda` (the first GPU).
    pub device: String,
    /// Steps between checkpoints (and the final one).
    pub checkpoint_every: usize,
    /// Checkpoints of runs in progress, per run fingerprint (resumed after a kill).
    pub work_dir: PathBuf,
    /// Where the finished weights are also written (for `register.reghead.weights`).
    pub publish: Option<PathBuf>,
    /// The identities' split: a JSON-lines file with `identity` and `split` per line (the
    /// release's `metadata/webdataset_samples.jsonl`, the fixture's `release/` copy).
    /// Without it, a hash split of the identities (`test_fraction` held out).
    pub splits: Option<PathBuf>,
    /// Share of identities held out by the hash split (without `splits`).
    pub test_fraction: f64,
    /// Identities never trained on, whatever the split (e.g. the default 8-identity
    /// fixture's, so that its demo scores a network trained on a larger fixture fairly).
    pub held_out: Vec<String>,
    /// Train on at most this many of the training identities (the first by name).
    pub max_identities: Option<usize>,
    /// The learning curve: held-out identities scored as training goes (`null`: none, as
    /// `every: 0`; a `null` section is otherwise its defaults, which score every 100 steps).
    #[serde(deserialize_with = "validation_or_none")]
    pub validation: ValidationConfig,
}

/// `train.surface_distance:` what L_surface's query-to-target half measures.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SurfaceDistance {
    /// The squared distance to the nearest target sample (the Chamfer distance both ways).
    /// Two independent samples of one surface are a spacing apart even where the surfaces
    /// agree, so most of the term is that floor, not the gap the tables measure.
    #[default]
    Point,
    /// rhpipe's: the squared distance to the nearest sample's tangent plane (along the
    /// target's face normal there), which is zero on the surface whatever the spacing: what
    /// visible Chamfer and depth error measure. The target-to-query half stays to the point,
    /// so that every part of the target pulls a query to it.
    Plane,
}

/// `train.decay:` a cosine from `learning_rate` down to `learning_rate * floor` at step
/// `steps`, flat afterwards (rhpipe's: the paper gives no schedule; at a constant 1e-3 the
/// held-out PSNR of a 3200-step run swung by 0.5 dB between scorings, BENCHMARKS.md). Its
/// horizon is its own key, not `train.steps`: the run's fingerprint leaves `train.steps`
/// out so that a longer run continues a shorter one, and a decay over `train.steps` would
/// make them different runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DecayConfig {
    /// The step at which the rate reaches its floor.
    pub steps: usize,
    /// The floor, as a fraction of `learning_rate`.
    pub floor: f64,
}

impl Default for DecayConfig {
    fn default() -> Self {
        DecayConfig { steps: 2000, floor: 0.05 }
    }
}

impl TrainConfig {
    /// The learning rate of optimiser step `step` (from 0).
    pub fn learning_rate_at(&self, step: usize) -> f64 {
        match &self.decay {
            None => self.learning_rate,
            Some(decay) => {
                let progress = (step as f64 / decay.steps.max(1) as f64).min(1.0);
                let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
                self.learning_rate * (decay.floor + (1.0 - decay.floor) * cosine)
            }
        }
    }
}

/// `train.validation:` the learning curve. Every `every` steps (and at the last) the
/// network so far registers `identities` held-out identities exactly as `register`'s
/// `reghead` method would (its rig, K and draws) and the results are scored: the
/// ground-truth error (with `ground_truth`) and PSNR, visible Chamfer and depth error of
/// renders in the protocol's first `views` evaluation views. It changes nothing of the
/// training (a run resumes whatever these are).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValidationConfig {
    /// Steps between scorings (0: none).
    pub every: usize,
    /// How many held-out identities: the first by name of those reaching `voxelize` that
    /// the run does not train on.
    pub identities: usize,
    /// The fixture's ground truth (what `register.ground_truth` names): the curve's GT
    /// error. Without it the curve has the rendered metrics only.
    pub ground_truth: Option<PathBuf>,
    /// Of the protocol's 8 evaluation views, the first `views` (yaw -45 and -15 at pitch
    /// -10 first).
    pub views: usize,
    /// Their side, pixels.
    pub image_size: u32,
}

/// `train.validation: null` turns the curve off (users write it so; before, serde read it
/// as the default section, which scores every 100 steps).
fn validation_or_none<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<ValidationConfig, D::Error> {
    Ok(Option::<ValidationConfig>::deserialize(deserializer)?
        .unwrap_or(ValidationConfig { every: 0, ..ValidationConfig::default() }))
}

impl Default for ValidationConfig {
    fn default() -> Self {
        ValidationConfig { every: 100, identities: 4, ground_truth: None, views: 2, image_size: 128 }
    }
}

/// One scoring of the learning curve (means over the validation identities' targets).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValidationScores {
    /// Mean vertex error against the ground truth (None without `validation.ground_truth`).
    pub gt_error: Option<f64>,
    pub psnr: Option<f64>,
    /// Visible Chamfer distance and depth error (None where no view had both surfaces).
    pub chamfer: Option<f64>,
    pub depth_error: Option<f64>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            model: ModelConfig::default(),
            steps: 2000,
            learning_rate: 1e-3,
            decay: None,
            weight_decay: 1e-4,
            targets_per_step: 3,
            anchors: 1000,
            queries: 6000,
            fixed_anchors: false,
            target_points: 6000,
            views: 2,
            image_size: 64,
            lambda_seg: 1.0,
            lambda_coarse: 10.0,
            lpips_weights: None,
            lambda_lpips: 0.1,
            lambda_surface: 0.0,
            surface_distance: SurfaceDistance::Point,
            init: None,
            seed: 1,
            device: "cpu".into(),
            checkpoint_every: 50,
            work_dir: PathBuf::from(".rhpipe/train"),
            publish: None,
            splits: None,
            test_fraction: 0.125,
            held_out: Vec::new(),
            max_identities: None,
            validation: ValidationConfig::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cosine_decay_falls_from_the_rate_to_its_floor_and_stays_there() {
        let constant = TrainConfig::default();
        assert_eq!(constant.learning_rate_at(0), constant.learning_rate_at(10_000));
        let decayed = TrainConfig { decay: Some(DecayConfig { steps: 100, floor: 0.1 }), ..TrainConfig::default() };
        let lr = decayed.learning_rate;
        assert_eq!(decayed.learning_rate_at(0), lr);
        assert!((decayed.learning_rate_at(50) - lr * 0.55).abs() < 1e-15);
        assert!((decayed.learning_rate_at(100) - lr * 0.1).abs() < 1e-15);
        assert_eq!(decayed.learning_rate_at(100), decayed.learning_rate_at(5000));
        assert!(decayed.learning_rate_at(30) > decayed.learning_rate_at(31));
    }

    #[test]
    fn a_null_validation_section_turns_the_learning_curve_off() {
        let read = |json: &str| serde_json::from_str::<TrainConfig>(json).unwrap().validation;
        assert_eq!(read(r#"{"validation": null}"#).every, 0);
        assert_eq!(read(r#"{"steps": 5}"#), ValidationConfig::default(), "a missing section is the defaults");
        assert_eq!(read(r#"{"validation": {"identities": 2}}"#).every, ValidationConfig::default().every);
        assert_eq!(read(r#"{"validation": {"every": 7}}"#).every, 7);
    }
}
