//! The metrics of one view pair, and of an item (the mean over its views).

use super::*;

/// The seven metrics of one view, in `METRIC_COLUMNS` order.
/// `camera` rendered both frames (the visible Chamfer searches along its pixels' rays).
pub fn view_metrics(
    pred: &Frame,
    target: &Frame,
    camera: &Camera,
    config: &EvaluateConfig,
    lpips: Option<&rhpipe_lpips::Lpips>,
) -> Result<[Option<f64>; 7], rhpipe_lpips::LpipsError> {
    let mut metrics = metrics_but_lpips(pred, target, camera, config);
    metrics[LPIPS] = lpips_of(pred, target, config, lpips)?;
    Ok(metrics)
}

/// The `lpips` column's index in `METRIC_COLUMNS`.
pub(super) const LPIPS: usize = 2;

/// [`view_metrics`] with LPIPS left missing: these are plain functions of the frames, so
/// views can run in parallel (the LPIPS network's tensors cannot be shared by threads).
pub(super) fn metrics_but_lpips(
    pred: &Frame,
    target: &Frame,
    camera: &Camera,
    config: &EvaluateConfig,
) -> [Option<f64>; 7] {
    let (w, h) = (target.width as usize, target.height as usize);
    [
        Some(rhpipe_metrics::psnr_capped(&pred.rgb, &target.rgb)),
        Some(rhpipe_metrics::ssim(&pred.rgb, &target.rgb, w, h, config.ssim_mode)),
        None,
        rhpipe_metrics::visible_chamfer(points(pred), points(target), camera, config.chamfer_squared),
        rhpipe_metrics::depth_error(&pred.depth, &target.depth, &pred.hit, &target.hit),
        rhpipe_metrics::normal_consistency(&pred.normal, &target.normal, &pred.hit, &target.hit, config.normals_signed),
        Some(rhpipe_metrics::silhouette_iou(&pred.hit, &target.hit)),
    ]
}

pub(super) fn lpips_of(
    pred: &Frame,
    target: &Frame,
    config: &EvaluateConfig,
    lpips: Option<&rhpipe_lpips::Lpips>,
) -> Result<Option<f64>, rhpipe_lpips::LpipsError> {
    lpips
        .map(|m| m.distance_between(&lpips_features(m, pred, config)?, &lpips_features(m, target, config)?))
        .transpose()
}

/// A render's LPIPS features (what [`lpips_of`] compares of its two frames).
pub(super) fn lpips_features(
    model: &rhpipe_lpips::Lpips,
    frame: &Frame,
    config: &EvaluateConfig,
) -> Result<rhpipe_lpips::Features, rhpipe_lpips::LpipsError> {
    model.features(&frame.rgb, frame.width as usize, frame.height as usize, config.lpips_legacy_01_input)
}

/// One method's rows on one scored expression: one per view (metrics only), then `mean`
/// with the views' mean metrics.
/// `lpips`: the model and the target views' [`rhpipe_lpips::Lpips::features`].
pub(super) fn view_rows(
    mean: Row,
    cameras: &[Camera],
    pred: &[Frame],
    target: &[Frame],
    config: &EvaluateConfig,
    lpips: Option<(&rhpipe_lpips::Lpips, &[rhpipe_lpips::Features])>,
) -> Result<Vec<Row>, rhpipe_lpips::LpipsError> {
    // The views in parallel too: each metric's own serial parts (the hit lists, the padded
    // planes, the one-pass means) then overlap. Every view's numbers are the same.
    let mut per_view: Vec<[Option<f64>; 7]> = pred
        .par_iter()
        .zip(target)
        .zip(cameras)
        .map(|((p, t), camera)| metrics_but_lpips(p, t, camera, config))
        .collect();
    if let Some((model, target_features)) = lpips {
        for ((metrics, p), t) in per_view.iter_mut().zip(pred).zip(target_features) {
            metrics[LPIPS] = Some(model.distance_between(&lpips_features(model, p, config)?, t)?);
        }
    }
    let mut rows: Vec<Row> = cameras
        .iter()
        .zip(&per_view)
        .map(|(camera, metrics)| Row {
            identity: mean.identity.clone(),
            expression: mean.expression.clone(),
            method: mean.method.clone(),
            view: camera.name.clone(),
            metrics: *metrics,
            seconds: mean.seconds,
            ..Row::default()
        })
        .collect();
    rows.push(Row { metrics: mean_metrics(&per_view), ..mean });
    Ok(rows)
}

/// Mean over views of each metric that every view has (PSNR: of the per-view dB values).
pub(super) fn mean_metrics(rows: &[[Option<f64>; 7]]) -> [Option<f64>; 7] {
    std::array::from_fn(|k| {
        let values: Option<Vec<f64>> = rows.iter().map(|r| r[k]).collect();
        values.filter(|v| !v.is_empty()).map(|v| v.iter().sum::<f64>() / v.len() as f64)
    })
}
