//! The anchor methods, `optim`, `reghead` and `reghead_fit`: the rig of an identity and the registration of each target.

use super::*;

/// Matching features per point: segmentation eye, mouth, then the chosen voxel feature
/// channels (by default albedo r, g, b: `feature_channels_of`).
pub(super) fn features_at(fields: Option<&(VoxelField, VoxelField)>, points: &[Vec3], channels: &[usize]) -> Vec<f32> {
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

/// A `register.feature_channels` entry past the voxel features' 8 channels.
#[derive(Debug, PartialEq, thiserror::Error)]
#[error("register.feature_channels names channel {0}; the voxel features have 8 (0-7)")]
pub(super) struct NoSuchChannel(usize);

/// The feature channels the matcher uses for an identity (see `RegisterConfig::feature_channels`).
pub(super) fn feature_channels_of(config: &RegisterConfig, feature_source: &str) -> Result<Vec<usize>, NoSuchChannel> {
    match &config.feature_channels {
        Some(channels) => match channels.iter().find(|c| **c >= 8) {
            Some(c) => Err(NoSuchChannel(*c)),
            None => Ok(channels.clone()),
        },
        None if feature_source == "latent" => Ok(Vec::new()),
        None => Ok(vec![4, 5, 6]),
    }
}

pub(super) fn stream_of(identity: &str) -> u64 {
    use sha2::{Digest, Sha256};
    let digest = Sha256::digest(identity.as_bytes());
    u64::from_le_bytes([digest[0], digest[1], digest[2], digest[3], digest[4], digest[5], digest[6], digest[7]])
}

/// The neutral's `anchors` and `queries` for an identity (its own stream of `anchor_seed`).
pub(super) fn rig_of(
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

/// Per target expression, the anchor transforms of `optim`, `reghead` or `reghead_fit` for
/// one identity (the rig and the per-identity set-up shared by its targets).
pub(super) type AnchorRegistration<'a> = Box<dyn Fn(&str) -> Result<Vec<PivotedSimilarity>, Rejection> + Sync + 'a>;

/// `optim`'s fit of one target: from scratch (`None`: both stages) or refining a start (the
/// local stage alone).
type SurfaceFit<'a> =
    Box<dyn Fn(&str, Option<&[PivotedSimilarity]>) -> Result<Vec<PivotedSimilarity>, Rejection> + Sync + 'a>;

pub(super) fn anchor_method<'a>(
    method: &Method,
    config: &'a RegisterConfig,
    neutral_name: &str,
    item: &'a Item,
    inputs: &'a RegistrationInputs,
    rig: &'a Rig,
    reghead: Option<&'a rhpipe_reghead::Registrar>,
) -> Result<AnchorRegistration<'a>, Rejection> {
    match method {
        Method::Reghead => network(config, neutral_name, item, inputs, rig, reghead),
        Method::RegheadFit => {
            let (predict, fit) = (
                network(config, neutral_name, item, inputs, rig, reghead)?,
                surface_fit(config, neutral_name, item, inputs, rig)?,
            );
            Ok(Box::new(move |e: &str| fit(e, Some(&predict(e)?))))
        }
        // `optim` (the other anchor method: `identity` and imported ones have no anchors).
        _ => {
            let fit = surface_fit(config, neutral_name, item, inputs, rig)?;
            Ok(Box::new(move |e: &str| fit(e, None)))
        }
    }
}

fn reject_identity(item: &Item, code: Code, message: String) -> Rejection {
    Rejection::identity(&item.identity, code, format!("identity {}: {message}", item.identity))
}

/// The target's aligned mesh, or the identity's rejection.
fn target_mesh<'a>(item: &Item, inputs: &'a RegistrationInputs, e: &str) -> Result<&'a Mesh, Rejection> {
    inputs.meshes.get(e).ok_or_else(|| reject_identity(item, Code::MissingMesh, format!("no aligned `{e}` mesh")))
}

/// A target's own random stream (its anchors' draws do not depend on the other targets).
fn target_stream(config: &RegisterConfig, item: &Item, e: &str) -> Rng {
    Rng::new(config.anchor_seed, stream_of(&format!("{}/{e}", item.identity)))
}

/// The network's prediction of each target, from the voxel tokens.
fn network<'a>(
    config: &'a RegisterConfig,
    neutral_name: &str,
    item: &'a Item,
    inputs: &'a RegistrationInputs,
    rig: &'a Rig,
    reghead: Option<&'a rhpipe_reghead::Registrar>,
) -> Result<AnchorRegistration<'a>, Rejection> {
    let Some(model) = reghead else {
        return Err(reject_identity(item, Code::BadConfig, "reghead: no weights loaded".into()));
    };
    let tokens = |e: &str| inputs.fields.get(e).map(|(f, s)| TokenField::from_fields(f, s, model.segmentation()));
    let neutral_field = tokens(neutral_name)
        .ok_or_else(|| reject_identity(item, Code::MissingVoxels, format!("no voxel tokens of `{neutral_name}`")))?;
    let graph = model.graph(&rig.anchors);
    Ok(Box::new(move |e: &str| {
        target_mesh(item, inputs, e)?;
        let target =
            tokens(e).ok_or_else(|| reject_identity(item, Code::MissingVoxels, format!("no voxel tokens of `{e}`")))?;
        // A network per target: libtorch tensors are not shared between threads (and
        // building one from the loaded weights costs microseconds).
        Ok(model.session().register(&rig.anchors, &graph, &neutral_field, &target, &mut target_stream(config, item, e)))
    }))
}

/// `optim` against each target's dense surface samples and voxel features.
fn surface_fit<'a>(
    config: &'a RegisterConfig,
    neutral_name: &str,
    item: &'a Item,
    inputs: &'a RegistrationInputs,
    rig: &'a Rig,
) -> Result<SurfaceFit<'a>, Rejection> {
    let channels = feature_channels_of(config, &inputs.feature_source)
        .map_err(|e| reject_identity(item, Code::BadConfig, e.to_string()))?;
    if inputs.feature_source == "latent" && config.feature_channels.is_none() {
        tracing::warn!("identity {}: the voxel features are a TRELLIS latent: optim matches on segmentation only (name latent channels in register.feature_channels to use them)", item.identity);
    }
    let query_features = features_at(inputs.fields.get(neutral_name), &rig.queries, &channels);
    Ok(Box::new(move |e: &str, start: Option<&[PivotedSimilarity]>| {
        let target = target_mesh(item, inputs, e)?;
        // Dense samples, not the vertices: a match's position is not quantised to the
        // reconstruction's vertex spacing. (A fresh stream: the network's draws are
        // unchanged; `reghead_fit`'s samples are the first of those `optim` draws.)
        let count = if start.is_some() { config.reghead_fit.target_samples } else { config.target_samples };
        let samples = SurfaceSampler::new(target).sample(count, &mut target_stream(config, item, e));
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
        Ok(match start {
            None => optim::register(&source, &target_side, &config.optim).transforms,
            Some(start) => {
                let refinement = OptimConfig { fine_iterations: config.reghead_fit.fine_iterations, ..config.optim };
                optim::refine(&source, &target_side, &refinement, start).transforms
            }
        })
    }))
}
