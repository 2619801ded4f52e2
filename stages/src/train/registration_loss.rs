//! The training loss of every registered method's predictions (`rhpipe bench loss`):
//! L_rend (and L_surface) of each `register` row against its aligned target, forward only,
//! as a training step would compute it ([`rhpipe_reghead::loss::rendering_loss`]). Every method's
//! prediction of a target is splatted under the same cameras against the same target
//! samples, so the methods' losses compare target by target: if the loss prefers `optim`'s
//! registrations where the rendered metrics do, `reghead`'s gap is one of optimisation;
//! if it cannot tell them apart, the loss is blind to what the tables measure.

use super::TrainError;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_reghead::TrainConfig;

/// One registration's L_rend terms.
#[derive(Debug, Clone)]
pub struct RegistrationLoss {
    pub identity: String,
    pub expression: String,
    pub method: String,
    pub rgb: f64,
    pub seg: f64,
    /// None without `train.lpips_weights`.
    pub lpips: Option<f64>,
    /// L_surface (measured whatever `train.lambda_surface` is).
    pub surface: f64,
    /// The loss as training weighs it (`rgb + lambda_seg seg (+ lambda_lpips lpips)
    /// + lambda_surface surface`).
    pub total: f64,
}

/// L_rend of every row of `register` with a prediction (the neutral's rows left out), in
/// the table's order; each target's draws come from `(seed, identity/expression)`.
#[cfg(feature = "torch")]
pub fn registration_losses(
    register: &[RecordBatch],
    align: &[RecordBatch],
    voxelize: &[RecordBatch],
    config: &TrainConfig,
    views: usize,
    seed: u64,
    neutral: &str,
) -> Result<Vec<RegistrationLoss>, TrainError> {
    use crate::mesh_rows::MeshAt;
    use crate::register::{gather_inputs, Outcome};
    use rayon::prelude::*;
    use rhpipe_reghead::loss::{one_libtorch_thread, rendering_loss, Registration};
    use rhpipe_reghead::neighbourhood::TokenField;
    one_libtorch_thread();
    let lpips =
        config.lpips_weights.as_deref().map(|p| rhpipe_lpips::Lpips::load(p, rhpipe_lpips::Device::Cpu)).transpose()?;
    let pending = gather_inputs(align, None, voxelize, neutral)?;
    let rows: Vec<(Outcome, Option<MeshAt>)> =
        Outcome::read(register)?.into_iter().zip(MeshAt::of_rows(register, None)?).collect();
    let identities: std::collections::BTreeSet<&str> =
        rows.iter().filter(|(r, _)| r.expression != neutral).map(|(r, _)| r.identity).collect();
    let mut out = Vec::new();
    for identity in identities {
        let missing = |what: String| TrainError::LossInput { identity: identity.to_string(), what };
        let inputs = pending.get(identity).ok_or_else(|| missing("not in `align`'s table".into()))?.decode();
        if inputs.feature_source != "geometry" {
            return Err(TrainError::NotGeometry { identity: identity.into(), features: inputs.feature_source });
        }
        // Each expression's tokens once, for every method registered to it.
        let fields: std::collections::BTreeMap<&str, TokenField> = inputs
            .fields
            .iter()
            .map(|(e, (f, s))| (e.as_str(), TokenField::from_fields(f, s, config.model.segmentation)))
            .collect();
        let field = |e: &str| fields.get(e).ok_or_else(|| missing(format!("expression {e}: no voxel row")));
        let mesh = |e: &str| inputs.meshes.get(e).ok_or_else(|| missing(format!("expression {e}: no aligned mesh")));
        let (neutral_mesh, neutral_field) = (mesh(neutral)?, field(neutral)?);
        let mine: Vec<&(Outcome, Option<MeshAt>)> = rows
            .iter()
            .filter(|(r, _)| r.identity == identity && r.expression != neutral && r.problem.is_none())
            .collect();
        let score = |(row, at): &&(Outcome, Option<MeshAt>), lpips: Option<&rhpipe_lpips::Lpips>| {
            let (e, method) = (row.expression, row.method);
            let at = at.ok_or_else(|| missing(format!("expression {e}, method {method}: no mesh")))?;
            let prediction = at
                .decode()
                .map_err(|err| missing(format!("expression {e}, method {method}: unreadable prediction: {err}")))?;
            let registration = Registration {
                neutral: neutral_mesh,
                neutral_field,
                prediction: &prediction,
                target: mesh(e)?,
                target_field: field(e)?,
            };
            let stream = rhpipe_geometry::rng::stream_of(&format!("{identity}/{e}"));
            let mut rng = rhpipe_geometry::rng::Rng::new(seed, stream);
            let loss = rendering_loss(config, lpips, &registration, views, &mut rng)?;
            Ok(RegistrationLoss {
                identity: identity.to_string(),
                expression: e.to_string(),
                method: method.to_string(),
                rgb: loss.rgb,
                seg: loss.seg,
                lpips: loss.lpips,
                surface: loss.surface,
                total: loss.total(config),
            })
        };
        // libtorch's LPIPS network is not shared across threads: with it, one after another.
        let losses: Vec<RegistrationLoss> = match &lpips {
            Some(network) => mine.iter().map(|r| score(r, Some(network))).collect::<Result<_, TrainError>>()?,
            None => mine.par_iter().map(|r| score(r, None)).collect::<Result<_, TrainError>>()?,
        };
        out.extend(losses);
    }
    Ok(out)
}

#[cfg(not(feature = "torch"))]
pub fn registration_losses(
    _: &[RecordBatch],
    _: &[RecordBatch],
    _: &[RecordBatch],
    _: &TrainConfig,
    _: usize,
    _: u64,
    _: &str,
) -> Result<Vec<RegistrationLoss>, TrainError> {
    Err(rhpipe_reghead::RegHeadError::Unavailable(rhpipe_reghead::UNAVAILABLE).into())
}
