//! Each method's neutral brought onto the target neutral (the identity, Procrustes or ICP).

use super::*;

/// Why a method's neutral could not be brought onto the target's.
#[derive(Debug, thiserror::Error)]
pub(super) enum NeutralAlignmentError {
    #[error("degenerate neutral")]
    Degenerate,
    #[error(transparent)]
    Embree(#[from] rhpipe_render::EmbreeError),
}

/// The similarity taking a method's neutral onto the target neutral (see the module docs).
pub(super) fn neutral_alignment(
    device: &Device,
    method: &str,
    predicted: &Mesh,
    corresponded: bool,
    target: &Mesh,
) -> Result<Similarity, NeutralAlignmentError> {
    // `identity` and `optim` are the aligned target neutral or deformations of it. (So are
    // `reghead`'s meshes; they go through the fit below, which finds the identity up to
    // rounding: kept so that its recorded numbers stay as they are.)
    if matches!(Method::named(method), Method::NoMotion | Method::Optim) {
        return Ok(Similarity::IDENTITY);
    }
    if corresponded && predicted.positions.len() == target.positions.len() {
        return Similarity::fit(&predicted.positions, &target.positions, None, true)
            .ok_or(NeutralAlignmentError::Degenerate);
    }
    // Similarity ICP: start from matching bounding boxes, then closest points.
    let ((lo_p, hi_p), (lo_t, hi_t)) = (predicted.bounds(), target.bounds());
    let extent = |lo: Vec3, hi: Vec3| (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max).max(1e-9);
    let scale = f64::from(extent(lo_t, hi_t) / extent(lo_p, hi_p));
    let centre = |lo: Vec3, hi: Vec3| -> [f64; 3] { std::array::from_fn(|k| f64::from(lo[k] + hi[k]) / 2.0) };
    let (cp, ct) = (centre(lo_p, hi_p), centre(lo_t, hi_t));
    let mut total = Similarity {
        scale,
        rotation: Similarity::IDENTITY.rotation,
        translation: std::array::from_fn(|k| ct[k] - scale * cp[k]),
    };
    let scene = device.scene(target)?;
    let stride = (predicted.positions.len() / 4000).max(1);
    let samples: Vec<Vec3> = predicted.positions.iter().step_by(stride).copied().collect();
    for _ in 0..30 {
        let moved: Vec<Vec3> = samples.iter().map(|p| total.apply(*p)).collect();
        let pairs: Vec<(Vec3, Vec3)> =
            moved.par_iter().filter_map(|p| scene.closest_point(*p, f32::INFINITY).map(|(q, _, _)| (*p, q))).collect();
        let (from, to): (Vec<Vec3>, Vec<Vec3>) = pairs.into_iter().unzip();
        let Some(step) = Similarity::fit(&from, &to, None, true) else { break };
        total = step.after(&total);
    }
    Ok(total)
}

/// A method's predictions with the similarity onto the target neutral: the methods with
/// a (readable) neutral, each fitted once.
pub(super) type MethodInputs<'i, 'a> = (&'i String, &'i Predictions<'a>, Similarity);

pub(super) fn method_alignments<'i, 'a>(
    device: &Device,
    neutral_name: &str,
    target_neutral: &Mesh,
    inputs: &'i EvaluationInputs<'a>,
) -> Result<Vec<MethodInputs<'i, 'a>>, (String, String)> {
    inputs
        .predictions
        .iter()
        .filter_map(|(method, predictions)| {
            predictions.get(neutral_name).map(|(at, corresponded, _)| (method, predictions, at, *corresponded))
        })
        .filter_map(|(method, predictions, at, corresponded)| {
            // A method without a readable neutral is not scored (as one without a neutral).
            let neutral =
                at.bytes().map_err(|m| (method.clone(), m.to_string())).map(|bytes| encode::decode(&bytes).ok());
            neutral.transpose().map(|neutral| {
                neutral.and_then(|neutral| {
                    neutral_alignment(device, method, &neutral, corresponded, target_neutral)
                        .map(|a| (method, predictions, a))
                        .map_err(|m| (method.clone(), m.to_string()))
                })
            })
        })
        .collect()
}
