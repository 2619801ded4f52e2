//! Training without correspondence (paper Sec. 3.4 and 4.1): per step one identity, three
//! random targets, anchors and queries re-drawn; `L = L_rend + lambda_coarse L_coarse` with
//! `L_rend = RGB L2 + lambda_seg seg L2 (+ lambda_lpips LPIPS of the RGB splats, when
//! `train.lpips_weights` is set)` of point splats (`splat`) under random cameras,
//! and `L_coarse = Chamfer(coarse anchors, a K-point subsample of the target points)`;
//! AdamW. The ground truth of a fixture is never read here. Every random draw of step `s`
//! comes from the stream `(seed, s)`, so a run resumed from a checkpoint takes exactly the
//! steps the uninterrupted run would have.

use crate::loss::{chamfer, rendering_terms, surface, Splats};
use crate::neighbourhood::TokenField;
use crate::network::{tensor, NeutralSide, RegHead};
use crate::params::{self, AdamW, CheckpointMeta};
pub use crate::training_set::{IdentityData, Shape, TrainingSet};
use crate::{RegHeadError, TrainConfig};
use inputs::{prepare, Prepared, TargetDraws};
use rayon::prelude::*;
use rhpipe_geometry::kdtree::KdTree;
use rhpipe_geometry::rng::Rng;
use std::path::{Path, PathBuf};

mod inputs;
use tch::{Device, Kind, Tensor};

/// One step's losses (means over its targets).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepLoss {
    pub step: usize,
    pub loss: f64,
    pub rgb: f64,
    pub seg: f64,
    pub coarse: f64,
    /// The LPIPS term (None when `train.lpips_weights` is not set; older curves lack it).
    #[serde(default)]
    pub lpips: Option<f64>,
    /// L_surface (None when `train.lambda_surface` is 0; older curves lack it).
    #[serde(default)]
    pub surface: Option<f64>,
    /// Wall time of the step (measured).
    pub seconds: f64,
    /// Where that time went (older curves lack it).
    #[serde(default)]
    pub phases: StepPhases,
    /// The learning curve's scores after this step, where it was scored (`train.validation`;
    /// the `train` stage scores, the trainer keeps them with the curve so a resumed run has
    /// them too).
    #[serde(default)]
    pub validation: Option<crate::ValidationScores>,
}

/// Where a step's time went, seconds (measured; libtorch on the CPU runs each operation when
/// it is called, so a clock around a phase times it). The targets' phases are summed over
/// the targets, which run in parallel: the phases can add up to more than the step.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepPhases {
    /// Reading the identity, the rig (anchors, queries, skinning), the target samples, their
    /// colours and splat scales: CPU work outside autograd ([`Trainer::train`] does it
    /// during the step before, beside that step's targets).
    pub prepare: f64,
    /// The network's forward pass and the skinning of the queries.
    pub forward: f64,
    /// The splats of prediction and target under the random cameras, L_rend (with its
    /// gradient carried back to the predicted points: `splat.rs`) and L_coarse.
    pub splats: f64,
    /// Backpropagation from the loss through the skinning and the network.
    pub backward: f64,
    pub optimiser: f64,
}

impl StepPhases {
    fn add(&mut self, other: &StepPhases) {
        self.prepare += other.prepare;
        self.forward += other.forward;
        self.splats += other.splats;
        self.backward += other.backward;
        self.optimiser += other.optimiser;
    }
}

/// Adds the time since `*mark` to `phase` and moves the mark to now.
fn lap(phase: &mut f64, mark: &mut std::time::Instant) {
    let now = std::time::Instant::now();
    *phase += (now - *mark).as_secs_f64();
    *mark = now;
}

/// The published weights keep the loss of every this many steps (see
/// [`Trainer::published_meta`]).
pub const PUBLISHED_CURVE_EVERY: usize = 10;

pub struct Trainer<'a> {
    pub config: &'a TrainConfig,
    pub model: RegHead,
    pub optimiser: AdamW,
    pub curve: Vec<StepLoss>,
    pub identities: Vec<String>,
    pub fingerprint: String,
    /// The frozen LPIPS network of the optional feature loss.
    lpips: Option<rhpipe_lpips::Lpips>,
    device: Device,
}

impl<'a> Trainer<'a> {
    /// A fresh run, or the one checkpointed at `resume` when it exists and belongs to this
    /// run (same fingerprint: config and training identities).
    pub fn new(
        config: &'a TrainConfig,
        identities: Vec<String>,
        fingerprint: String,
        resume: &Path,
        device: Device,
    ) -> Result<Trainer<'a>, RegHeadError> {
        // One libtorch thread: a step runs its targets in parallel itself, and libtorch's idle
        // OpenMP workers spin-wait on the cores that work needs (with the default threads a
        // step took 2.5-3.5x as long on 2 cores).
        tch::set_num_threads(1);
        if !config.model.global_matcher && !config.model.local_matcher {
            return Err(RegHeadError::NothingToTrain);
        }
        if config.queries != config.target_points {
            tracing::warn!(
                "train: {} queries against {} target points: the splats' widths follow the point spacing, so \
                 the two sides' images differ where the surfaces agree (set train.target_points = train.queries)",
                config.queries,
                config.target_points
            );
        }
        let lpips = config.lpips_weights.as_deref().map(|path| rhpipe_lpips::Lpips::load(path, device)).transpose()?;
        if resume.is_file() {
            let loaded = params::load(resume, device)?;
            if loaded.meta.fingerprint == fingerprint {
                if let Some((m, v)) = loaded.moments {
                    let model = RegHead::from_params(config.model.clone(), loaded.params);
                    let mut optimiser = AdamW::new(&model.params, config.learning_rate, config.weight_decay);
                    optimiser.step = loaded.meta.step;
                    optimiser.m = m;
                    optimiser.v = v;
                    let curve = serde_json::from_value(loaded.meta.training.get("curve").cloned().unwrap_or_default())
                        .unwrap_or_default();
                    tracing::info!("train: resuming from {} at step {}", resume.display(), loaded.meta.step);
                    return Ok(Trainer { config, model, optimiser, curve, identities, fingerprint, lpips, device });
                }
            }
            tracing::warn!("train: {} is another run's checkpoint: starting afresh", resume.display());
        }
        let (model, identities) = match &config.init {
            None => (RegHead::new(config.model.clone(), config.seed, device), identities),
            Some(path) => initial(config, path, identities, device)?,
        };
        let optimiser = AdamW::new(&model.params, config.learning_rate, config.weight_decay);
        Ok(Trainer { config, model, optimiser, curve: Vec::new(), identities, fingerprint, lpips, device })
    }

    pub fn step_count(&self) -> usize {
        self.optimiser.step
    }

    /// The checkpoint's meta: the model, the training config and the whole loss curve (a
    /// resumed run continues it).
    pub fn meta(&self) -> CheckpointMeta {
        self.meta_with_curve(&self.curve.iter().collect::<Vec<_>>())
    }

    /// The published weights' meta: the loss curve every `PUBLISHED_CURVE_EVERY` steps, at
    /// every scored step and at the last. The whole curve is the `train` table's rows (and
    /// `<publish>.loss.csv`); in the weights it would be most of the file (6.5 MB of JSON
    /// for 20,000 steps).
    pub fn published_meta(&self) -> CheckpointMeta {
        let last = self.curve.last().map(|r| r.step);
        let kept: Vec<&StepLoss> = self
            .curve
            .iter()
            .filter(|r| r.step % PUBLISHED_CURVE_EVERY == 0 || r.validation.is_some() || Some(r.step) == last)
            .collect();
        self.meta_with_curve(&kept)
    }

    fn meta_with_curve(&self, curve: &[&StepLoss]) -> CheckpointMeta {
        let mut training = serde_json::to_value(self.config).unwrap_or_default();
        if let Some(map) = training.as_object_mut() {
            map.insert("curve".into(), serde_json::to_value(curve).unwrap_or_default());
        }
        CheckpointMeta {
            format: params::FORMAT.into(),
            model: self.config.model.clone(),
            step: self.optimiser.step,
            training_identities: self.identities.clone(),
            training,
            fingerprint: self.fingerprint.clone(),
        }
    }

    /// Writes the training checkpoint (parameters + optimiser moments).
    pub fn checkpoint(&self, path: &Path) -> Result<(), RegHeadError> {
        params::save(path, &self.model.params, Some(&self.optimiser), &self.meta())
    }

    /// One optimiser step on `set`; the step's draws come from `(seed, step)`. The targets
    /// run in parallel (rayon, one libtorch thread each), each to its own gradients, which
    /// are summed in the targets' order: the same step whatever the number of threads.
    pub fn step(&mut self, set: &(impl TrainingSet + ?Sized)) -> Result<StepLoss, RegHeadError> {
        let started = std::time::Instant::now();
        let prepared = prepare(self.config, set, self.optimiser.step)?;
        Ok(self.step_prepared(started, prepared, || ())?.0)
    }

    /// Steps until `until`, calling `after` after each (checkpoints, the learning curve).
    /// Each step's inputs are made while the step before runs its targets — they come from
    /// the set and the step's stream alone, not from the parameters, so the steps are the
    /// ones [`Trainer::step`] takes (with 3 targets on 2 cores one core waits for the third,
    /// and the next step's reading and drawing fill that wait). A bad input of the next
    /// step fails that step, after `after` has seen this one.
    pub fn train<S, E>(
        &mut self,
        set: &S,
        until: usize,
        mut after: impl FnMut(&mut Self, &StepLoss) -> Result<(), E>,
    ) -> Result<(), E>
    where
        S: TrainingSet + ?Sized,
        E: From<RegHeadError>,
    {
        let mut upcoming: Option<Result<Prepared, RegHeadError>> = None;
        while self.optimiser.step < until {
            let started = std::time::Instant::now();
            let prepared = match upcoming.take() {
                Some(prepared) => prepared?,
                None => prepare(self.config, set, self.optimiser.step)?,
            };
            let (config, next) = (self.config, self.optimiser.step + 1);
            let (record, prefetched) =
                self.step_prepared(started, prepared, || (next < until).then(|| prepare(config, set, next)))?;
            upcoming = prefetched;
            after(self, &record)?;
        }
        Ok(())
    }

    /// The step of `prepared` (begun at `started`), with `beside` run in parallel with its
    /// targets.
    fn step_prepared<T: Send>(
        &mut self,
        started: std::time::Instant,
        prepared: Prepared,
        beside: impl FnOnce() -> T + Send,
    ) -> Result<(StepLoss, T), RegHeadError> {
        let mut phases = StepPhases { prepare: prepared.seconds, ..StepPhases::default() };
        let step = self.optimiser.step;
        let Prepared { rig, graph, neutral_field, query_colours, query_sigma, targets, .. } = &prepared;
        let d = self.device;
        let (k, n) = (rig.anchors.len() as i64, rig.queries.len() as i64);
        let kk = rig.query_skinning.neighbours_per_query as i64;
        let shared = SharedStep {
            config: self.config,
            model: &self.model,
            lpips: self.lpips.as_ref(),
            neutral: NeutralSide { anchors: &rig.anchors, field: neutral_field },
            graph,
            anchors: tensor(&rig.anchors.iter().flatten().copied().collect::<Vec<_>>(), &[k, 3], d),
            queries: tensor(&rig.queries.iter().flatten().copied().collect::<Vec<_>>(), &[n, 3], d),
            index: Tensor::from_slice(&rig.query_skinning.anchors.iter().map(|a| i64::from(*a)).collect::<Vec<_>>())
                .view([n, kk])
                .to_device(d),
            weights: tensor(&rig.query_skinning.weights, &[n, kk], d),
            query_colours,
            query_sigma,
            device: d,
        };
        let scale = targets.len().max(1) as f64;
        let (outcomes, beside) = rayon::join(
            || targets.par_iter().map(|draws| shared.target(draws, scale)).collect::<Result<Vec<TargetOutcome>, _>>(),
            beside,
        );
        let outcomes = outcomes?;
        let mut sums = [0.0f64; 5];
        let mut loss = 0.0;
        for outcome in &outcomes {
            loss += outcome.loss;
            sums.iter_mut().zip(outcome.terms).for_each(|(sum, term)| *sum += term);
            phases.add(&outcome.phases);
        }
        if !loss.is_finite() {
            return Err(RegHeadError::Diverged { step, loss });
        }
        let mark = std::time::Instant::now();
        // Each parameter's gradient: the targets' in their order.
        let names: Vec<&String> = self.model.params.tensors.keys().collect();
        let mut gradients = std::collections::BTreeMap::new();
        for (i, name) in names.iter().enumerate() {
            let mut sum: Option<Tensor> = None;
            for outcome in &outcomes {
                let g = &outcome.gradients[i];
                if g.defined() {
                    sum = Some(match sum {
                        Some(s) => s + g,
                        None => g.shallow_clone(),
                    });
                }
            }
            if let Some(sum) = sum {
                gradients.insert((*name).clone(), sum);
            }
        }
        self.optimiser.lr = self.config.learning_rate_at(step);
        self.optimiser.step(&mut self.model.params, &gradients);
        phases.optimiser += mark.elapsed().as_secs_f64();
        let record = StepLoss {
            step: step + 1,
            loss,
            rgb: sums[0] / scale,
            seg: sums[1] / scale,
            coarse: sums[2] / scale,
            lpips: self.lpips.as_ref().map(|_| sums[3] / scale),
            surface: (self.config.lambda_surface > 0.0).then(|| sums[4] / scale),
            seconds: started.elapsed().as_secs_f64(),
            phases,
            validation: None,
        };
        self.curve.push(record);
        Ok((record, beside))
    }
}

/// `train.init`'s network, and the identities the result has been trained on: this run's
/// and the initial weights' (so that `register` knows every head the network saw).
fn initial(
    config: &TrainConfig,
    path: &Path,
    mut identities: Vec<String>,
    device: Device,
) -> Result<(RegHead, Vec<String>), RegHeadError> {
    let loaded = params::load(path, device)?;
    if loaded.meta.model != config.model {
        return Err(RegHeadError::Checkpoint {
            path: path.display().to_string(),
            message: format!(
                "train.init's network is not train.model: it has {:?}, the run {:?}",
                loaded.meta.model, config.model
            ),
        });
    }
    for name in loaded.meta.training_identities {
        if !identities.contains(&name) {
            identities.push(name);
        }
    }
    tracing::info!("train: starting from {} (trained {} steps)", path.display(), loaded.meta.step);
    Ok((RegHead::from_params(config.model.clone(), loaded.params), identities))
}

/// What a step's targets share: the network, the rig's tensors, the neutral side.
struct SharedStep<'a> {
    config: &'a TrainConfig,
    model: &'a RegHead,
    lpips: Option<&'a rhpipe_lpips::Lpips>,
    neutral: NeutralSide<'a>,
    graph: &'a [u32],
    anchors: Tensor,
    queries: Tensor,
    index: Tensor,
    weights: Tensor,
    query_colours: &'a [f32],
    query_sigma: &'a [f32],
    device: Device,
}

// SAFETY: the targets of a step read these tensors (the parameters, the rig's inputs) and
// build their own autograd graphs from them; nothing writes to them until every target has
// returned (the optimiser runs after the parallel section). libtorch supports concurrent
// reads of a tensor and concurrent graphs over shared leaves (its autograd is thread-safe;
// each target's gradients come from its own backward pass, not accumulated into `.grad`).
// tch leaves `Tensor` `!Sync` only because it cannot know how a tensor is shared.
unsafe impl Sync for SharedStep<'_> {}

/// One target's losses, their gradients and its phases.
struct TargetOutcome {
    /// The target's share of the step's loss (its total / the step's targets).
    loss: f64,
    /// RGB L2, segmentation L2, L_coarse, LPIPS, L_surface (0 when off), unweighted.
    terms: [f64; 5],
    /// Per parameter in name order: d loss / d parameter (undefined where unused).
    gradients: Vec<Tensor>,
    phases: StepPhases,
}

impl SharedStep<'_> {
    /// The network on one target, its losses and their gradients (the loss divided by
    /// `scale`, the step's number of targets).
    fn target(&self, draws: &TargetDraws, scale: f64) -> Result<TargetOutcome, RegHeadError> {
        let (mut phases, mut mark) = (StepPhases::default(), std::time::Instant::now());
        let d = self.device;
        let prediction = self.model.forward(&self.neutral, &draws.field, &draws.global, self.graph);
        let deformed = prediction.transforms.deform(&self.anchors, &self.queries, &self.index, &self.weights);
        lap(&mut phases.forward, &mut mark);
        let p = draws.samples.len() as i64;
        let target_points = tensor(&draws.samples.iter().flatten().copied().collect::<Vec<_>>(), &[p, 3], d);
        let predicted = Splats { points: &deformed, colours: self.query_colours, sigma: self.query_sigma };
        let wanted = Splats { points: &target_points, colours: &draws.colours, sigma: &draws.sigma };
        let rendering = rendering_terms(self.lpips, &predicted, &wanted, &draws.cameras)?;
        let coarse = if self.config.model.global_matcher {
            let k = draws.picks.len() as i64;
            let picks = tensor(&draws.picks.iter().flatten().copied().collect::<Vec<_>>(), &[k, 3], d);
            chamfer(&prediction.coarse_anchors, &picks, &draws.picks, &KdTree::new(&draws.picks))
        } else {
            Tensor::zeros([], (Kind::Float, d))
        };
        let value = |t: &Tensor| t.double_value(&[]);
        let lpips = rendering.lpips.as_ref().map_or(0.0, value);
        let mut terms = [value(&rendering.rgb), value(&rendering.seg), value(&coarse), lpips, 0.0];
        let mut total = rendering.weighted(self.config)? + coarse * self.config.lambda_coarse;
        if self.config.lambda_surface > 0.0 {
            let distance = self.config.surface_distance;
            let surface = surface(distance, &deformed, &target_points, &draws.samples, &draws.tree, &draws.normals);
            terms[4] = surface.double_value(&[]);
            total = total + surface * self.config.lambda_surface;
        }
        let total = total / scale;
        lap(&mut phases.splats, &mut mark);
        let parameters: Vec<&Tensor> = self.model.params.tensors.values().collect();
        // libtorch's backward of a loss with no graph crashes the process (not an error).
        if !total.requires_grad() {
            return Err(RegHeadError::NothingToTrain);
        }
        let gradients = Tensor::f_run_backward(&[&total], &parameters, false, false)?;
        lap(&mut phases.backward, &mut mark);
        Ok(TargetOutcome { loss: total.double_value(&[]), terms, gradients, phases })
    }
}

/// Where a run keeps its checkpoint: `<work_dir>/<fingerprint>/checkpoint.safetensors`.
pub fn checkpoint_path(work_dir: &Path, fingerprint: &str) -> PathBuf {
    work_dir.join(fingerprint).join("checkpoint.safetensors")
}

/// Inference: the per-anchor transforms registering the neutral to one target, without
/// gradients; the global tokens are drawn from `rng`.
pub fn infer(
    model: &RegHead,
    neutral: &NeutralSide,
    graph: &[u32],
    target: &TokenField,
    rng: &mut Rng,
) -> Vec<rhpipe_motion::PivotedSimilarity> {
    let global = target.draw_global(model.config.global_tokens, rng);
    tch::no_grad(|| model.forward(neutral, target, &global, graph).transforms.to_similarities())
}

/// `cpu` or `cuda` (the first GPU, when this libtorch has CUDA and sees one).
pub fn device(name: &str) -> Result<Device, RegHeadError> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" => tch::Cuda::is_available().then_some(Device::Cuda(0)).ok_or(RegHeadError::NoCuda),
        other => Err(RegHeadError::UnknownDevice(other.to_string())),
    }
}
