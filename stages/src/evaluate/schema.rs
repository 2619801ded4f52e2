//! `evaluate`'s output table: its columns, the row the stage writes and the reader `report` uses.

use super::*;

pub const AMPLITUDE_COLUMNS: [&str; 8] = [
    "eye_target_depth",
    "eye_pred_depth",
    "eye_target_rgb",
    "eye_pred_rgb",
    "mouth_target_depth",
    "mouth_pred_depth",
    "mouth_target_rgb",
    "mouth_pred_rgb",
];

/// Which of a region's four local amplitudes: A_target or A_pred, of depth or RGB change.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Amplitude {
    TargetDepth,
    PredDepth,
    TargetRgb,
    PredRgb,
}

impl Amplitude {
    pub const ALL: [Amplitude; 4] =
        [Amplitude::TargetDepth, Amplitude::PredDepth, Amplitude::TargetRgb, Amplitude::PredRgb];

    /// Its place in a row's `amplitudes` and in [`AMPLITUDE_COLUMNS`]: regions in
    /// `segment::REGIONS` order, each with its four amplitudes in [`Amplitude::ALL`] order.
    pub fn slot(self, region: usize) -> usize {
        region * Self::ALL.len() + self as usize
    }
}

pub const METRIC_COLUMNS: [&str; 7] =
    ["psnr", "ssim", "lpips", "chamfer", "depth_error", "normal_consistency", "silhouette_iou"];

crate::table_row! {
    /// A row of `evaluate`'s table as stored (the module's schema), borrowed from the batch.
    pub struct Evaluated<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub method: &'a str,
        pub view: &'a str,
        pub psnr: Option<f64>,
        pub ssim: Option<f64>,
        pub lpips: Option<f64>,
        pub chamfer: Option<f64>,
        pub depth_error: Option<f64>,
        pub normal_consistency: Option<f64>,
        pub silhouette_iou: Option<f64>,
        pub eye_target_depth: Option<f64>,
        pub eye_pred_depth: Option<f64>,
        pub eye_target_rgb: Option<f64>,
        pub eye_pred_rgb: Option<f64>,
        pub mouth_target_depth: Option<f64>,
        pub mouth_pred_depth: Option<f64>,
        pub mouth_target_rgb: Option<f64>,
        pub mouth_pred_rgb: Option<f64>,
        pub method_seconds: f64,
        pub lpips_status: &'a str,
        pub protocol: &'a str,
        pub thumbnail_target: Option<&'a [u8]>,
        pub thumbnail_pred: Option<&'a [u8]>,
    }
}

impl<'a> Evaluated<'a> {
    /// The stored row of `row`, with its shard's LPIPS status and protocol.
    pub fn of(row: &'a Row, lpips_status: &'a str, protocol: &'a str) -> Self {
        let [psnr, ssim, lpips, chamfer, depth_error, normal_consistency, silhouette_iou] = row.metrics;
        let [eye_target_depth, eye_pred_depth, eye_target_rgb, eye_pred_rgb, mouth_target_depth, mouth_pred_depth, mouth_target_rgb, mouth_pred_rgb] =
            row.amplitudes;
        Evaluated {
            identity: &row.identity,
            expression: &row.expression,
            method: &row.method,
            view: &row.view,
            psnr,
            ssim,
            lpips,
            chamfer,
            depth_error,
            normal_consistency,
            silhouette_iou,
            eye_target_depth,
            eye_pred_depth,
            eye_target_rgb,
            eye_pred_rgb,
            mouth_target_depth,
            mouth_pred_depth,
            mouth_target_rgb,
            mouth_pred_rgb,
            method_seconds: row.seconds,
            lpips_status,
            protocol,
            thumbnail_target: row.thumbnails.as_ref().map(|t| t.0.as_slice()),
            thumbnail_pred: row.thumbnails.as_ref().map(|t| t.1.as_slice()),
        }
    }

    /// The row as the stage and `report` work with it (metrics and amplitudes in
    /// [`METRIC_COLUMNS`] and [`AMPLITUDE_COLUMNS`] order).
    pub fn row(&self) -> Row {
        Row {
            identity: self.identity.to_string(),
            expression: self.expression.to_string(),
            method: self.method.to_string(),
            view: self.view.to_string(),
            metrics: [
                self.psnr,
                self.ssim,
                self.lpips,
                self.chamfer,
                self.depth_error,
                self.normal_consistency,
                self.silhouette_iou,
            ],
            amplitudes: [
                self.eye_target_depth,
                self.eye_pred_depth,
                self.eye_target_rgb,
                self.eye_pred_rgb,
                self.mouth_target_depth,
                self.mouth_pred_depth,
                self.mouth_target_rgb,
                self.mouth_pred_rgb,
            ],
            seconds: self.method_seconds,
            thumbnails: self.thumbnail_target.zip(self.thumbnail_pred).map(|(t, p)| (t.to_vec(), p.to_vec())),
        }
    }
}

/// A row of `evaluate`'s table as the stage and `report` work with it ([`Evaluated`]: as stored).
#[derive(Clone, Default)]
pub struct Row {
    pub identity: String,
    pub expression: String,
    pub method: String,
    /// A view's name, or `mean` (the mean over the views, with the local amplitudes).
    pub view: String,
    /// In [`METRIC_COLUMNS`] order; `None` where a metric is missing.
    pub metrics: [Option<f64>; 7],
    /// In [`AMPLITUDE_COLUMNS`] order ([`Amplitude::slot`]).
    pub amplitudes: [Option<f64>; 8],
    /// `method_seconds`.
    pub seconds: f64,
    /// (target, prediction) PNGs of the front view, on `mean` rows.
    pub thumbnails: Option<(Vec<u8>, Vec<u8>)>,
}

impl Row {
    /// Whether the row has metrics: the registration neutral's rows carry local amplitudes
    /// only (it is not scored, but it is the open-mouth amplitude target).
    pub fn is_scored(&self) -> bool {
        self.metrics.iter().any(Option::is_some)
    }
}

/// A row as read back, with the shard's protocol and LPIPS status (borrowed from the batch).
pub struct EvaluatedRow<'a> {
    pub row: Row,
    /// [`protocol`]'s JSON.
    pub protocol: &'a str,
    pub lpips_status: &'a str,
}

/// The one reader of `evaluate`'s table.
pub fn read(batches: &[RecordBatch]) -> Result<Vec<EvaluatedRow<'_>>, table::TableError> {
    Ok(Evaluated::read(batches)?
        .into_iter()
        .map(|stored| EvaluatedRow { row: stored.row(), protocol: stored.protocol, lpips_status: stored.lpips_status })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The metric and amplitude names the report prints are the stored columns, in order.
    #[test]
    fn the_named_columns_are_the_stored_ones() {
        assert_eq!(Evaluated::COLUMNS[4..11], METRIC_COLUMNS);
        assert_eq!(Evaluated::COLUMNS[11..19], AMPLITUDE_COLUMNS);
        let row = Row {
            identity: "a".into(),
            metrics: std::array::from_fn(|k| Some(k as f64)),
            amplitudes: std::array::from_fn(|k| (k % 2 == 0).then_some(10.0 + k as f64)),
            thumbnails: Some((vec![1], vec![2])),
            ..Row::default()
        };
        let batch = Evaluated::write(&[Evaluated::of(&row, "ok", "{}")]).unwrap();
        let back = read(std::slice::from_ref(&batch)).unwrap();
        assert_eq!((back[0].row.metrics, back[0].row.amplitudes), (row.metrics, row.amplitudes));
        assert_eq!((back[0].row.thumbnails.clone(), back[0].lpips_status), (row.thumbnails, "ok"));
    }
}
