//! The learning curve (`train.validation`): held-out identities registered by the network
//! so far, exactly as `register`'s `reghead` method registers them (the same rig, K and
//! draws: [`crate::register::reghead_meshes`]), and scored — the ground-truth error, and
//! PSNR, visible Chamfer and depth error of renders in a few of the protocol's evaluation
//! views (`evaluate`'s metrics, its default config). The targets' renders are made once.
//! Not `evaluate`'s numbers: no LPIPS, fewer views, and no Procrustes fit of the neutral
//! (the identity to rounding for `reghead`).

use super::TrainError;
use crate::evaluate::{render_all, view_metrics, EvaluateConfig, METRIC_COLUMNS};
use crate::register::{reghead_meshes, Pending, RegisterConfig, RegistrationInputs};
use rhpipe_engine::Item;
use rhpipe_geometry::{Camera, ViewSet};
use rhpipe_reghead::{ValidationConfig, ValidationScores};
use rhpipe_render::{Device, Frame};
use std::collections::BTreeMap;
use std::path::Path;

/// A held-out identity of the curve: its item, inputs and the targets' renders.
struct Held {
    item: Item,
    inputs: RegistrationInputs,
    /// Per target expression, its aligned mesh's frames in `cameras`.
    targets: BTreeMap<String, Vec<Frame>>,
}

pub(super) struct Validation {
    register: RegisterConfig,
    evaluate: EvaluateConfig,
    neutral: String,
    identities: Vec<Held>,
    cameras: Vec<Camera>,
    device: Device,
}

/// The position of a metric in `evaluate`'s metric arrays.
fn metric(name: &str) -> usize {
    METRIC_COLUMNS.iter().position(|c| *c == name).unwrap_or_else(|| unreachable!("no metric column `{name}`"))
}

impl Validation {
    /// The curve's identities: the first `config.identities` by name of `items` that are not
    /// `training`. None when the curve is off or no identity is held out.
    pub(super) fn new(
        config: &ValidationConfig,
        items: &[Item],
        training: &[String],
        pending: &BTreeMap<&str, Pending>,
        digests: &BTreeMap<String, BTreeMap<String, String>>,
        neutral: &str,
    ) -> Result<Option<Validation>, TrainError> {
        if config.every == 0 || config.identities == 0 {
            return Ok(None);
        }
        let mut held_out: Vec<&Item> = items.iter().filter(|i| training.binary_search(&i.identity).is_err()).collect();
        held_out.sort_by(|a, b| a.identity.cmp(&b.identity));
        held_out.truncate(config.identities);
        if held_out.is_empty() {
            tracing::warn!("train.validation: every identity reaching `voxelize` is trained on: no learning curve");
            return Ok(None);
        }
        let device = Device::new("verbose=0")?;
        let size = config.image_size.max(1);
        let cameras: Vec<Camera> =
            ViewSet::Evaluation.cameras(size, size).into_iter().take(config.views.max(1)).collect();
        let mut identities = Vec::new();
        for item in held_out {
            let Some(p) = pending.get(item.identity.as_str()) else { continue };
            let mut inputs = p.decode();
            inputs.reconstructions = digests.get(&item.identity).cloned().unwrap_or_default();
            let mut targets = BTreeMap::new();
            for (expression, mesh) in inputs.meshes.iter().filter(|(e, _)| *e != neutral) {
                targets.insert(expression.clone(), render_all(&device, mesh, &cameras)?);
            }
            identities.push(Held { item: item.clone(), inputs, targets });
        }
        let register = RegisterConfig { ground_truth: config.ground_truth.clone(), ..RegisterConfig::default() };
        tracing::info!(
            "train.validation: {} held-out identities every {} steps ({})",
            identities.len(),
            config.every,
            identities.iter().map(|h| h.item.identity.as_str()).collect::<Vec<_>>().join(", ")
        );
        Ok(Some(Validation {
            register,
            evaluate: EvaluateConfig::default(),
            neutral: neutral.to_string(),
            identities,
            cameras,
            device,
        }))
    }

    /// The scores of the network whose weights are the safetensors file `weights`.
    pub(super) fn score(&self, weights: &Path) -> Result<ValidationScores, TrainError> {
        let registrar = rhpipe_reghead::Registrar::load(weights, "cpu")?;
        let (psnr, chamfer, depth) = (metric("psnr"), metric("chamfer"), metric("depth_error"));
        let mut sums = [Mean::default(), Mean::default(), Mean::default(), Mean::default()];
        for held in &self.identities {
            let meshes =
                reghead_meshes(&self.register, &self.neutral, &self.device, &held.item, &held.inputs, &registrar)
                    .map_err(|r| TrainError::Validation(r.message))?;
            for (expression, mesh, gt) in meshes {
                let Some(target) = held.targets.get(&expression) else { continue };
                sums[0].add(gt.map(f64::from));
                let frames = render_all(&self.device, &mesh, &self.cameras)?;
                for ((pred, target), camera) in frames.iter().zip(target).zip(&self.cameras) {
                    let metrics = view_metrics(pred, target, camera, &self.evaluate, None)?;
                    sums[1].add(metrics[psnr]);
                    sums[2].add(metrics[chamfer]);
                    sums[3].add(metrics[depth]);
                }
            }
        }
        Ok(ValidationScores {
            gt_error: sums[0].mean(),
            psnr: sums[1].mean(),
            chamfer: sums[2].mean(),
            depth_error: sums[3].mean(),
        })
    }
}

/// A mean over the values that are there.
#[derive(Default)]
struct Mean {
    sum: f64,
    count: usize,
}

impl Mean {
    fn add(&mut self, value: Option<f64>) {
        if let Some(v) = value.filter(|v| v.is_finite()) {
            self.sum += v;
            self.count += 1;
        }
    }

    fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }
}
