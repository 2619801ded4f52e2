//! The anchor methods, `optim` and `reghead`: the rig of an identity and the registration of each target.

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

/// The feature channels the matcher uses for an identity (see `RegisterConfig::feature_channels`).
pub(super) fn feature_channels_of(config: &RegisterConfig, feature_source: &str) -> Result<Vec<usize>, String> {
    match &config.feature_channels {
        Some(channels) => match channels.iter().find(|c| **c >= 8) {
            Some(c) => Err(format!("register.feature_channels names channel {c}; the voxel features have 8 (0-7)")),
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

/// Per target expression, the anchor transforms of `optim` or `reghead` for one identity
/// (the rig and the per-identity set-up shared by its targets).
pub(super) type AnchorRegistration<'a> = Box<dyn Fn(&str) -> Result<Vec<PivotedSimilarity>, Rejection> + Sync + 'a>;

pub(super) fn anchor_method<'a>(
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
