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

pub fn output_schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("identity", DataType::Utf8, false),
        Field::new("expression", DataType::Utf8, false),
        Field::new("method", DataType::Utf8, false),
        Field::new("view", DataType::Utf8, false),
    ];
    fields.extend(METRIC_COLUMNS.iter().map(|c| Field::new(*c, DataType::Float64, true)));
    fields.extend(AMPLITUDE_COLUMNS.iter().map(|c| Field::new(*c, DataType::Float64, true)));
    fields.extend([
        Field::new("method_seconds", DataType::Float64, false),
        Field::new("lpips_status", DataType::Utf8, false),
        Field::new("protocol", DataType::Utf8, false),
        Field::new("thumbnail_target", DataType::Binary, true),
        Field::new("thumbnail_pred", DataType::Binary, true),
    ]);
    Arc::new(Schema::new(fields))
}

/// A row of `evaluate`'s table: the stage writes them, [`read`] gives them back.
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
    let f64_at = |col: &Float64Array, i: usize| col.is_valid(i).then(|| col.value(i));
    let mut rows = Vec::new();
    for b in batches {
        let (ids, exprs) = (column::<StringArray>(b, "identity")?, column::<StringArray>(b, "expression")?);
        let (methods, views) = (column::<StringArray>(b, "method")?, column::<StringArray>(b, "view")?);
        let metrics: Vec<&Float64Array> =
            METRIC_COLUMNS.iter().map(|c| column::<Float64Array>(b, c)).collect::<Result<_, _>>()?;
        let amplitudes: Vec<&Float64Array> =
            AMPLITUDE_COLUMNS.iter().map(|c| column::<Float64Array>(b, c)).collect::<Result<_, _>>()?;
        let seconds = column::<Float64Array>(b, "method_seconds")?;
        let (protocols, status) = (column::<StringArray>(b, "protocol")?, column::<StringArray>(b, "lpips_status")?);
        let thumbs = (column::<BinaryArray>(b, "thumbnail_target")?, column::<BinaryArray>(b, "thumbnail_pred")?);
        for i in 0..b.num_rows() {
            let row = Row {
                identity: ids.value(i).to_string(),
                expression: exprs.value(i).to_string(),
                method: methods.value(i).to_string(),
                view: views.value(i).to_string(),
                metrics: std::array::from_fn(|k| f64_at(metrics[k], i)),
                amplitudes: std::array::from_fn(|k| f64_at(amplitudes[k], i)),
                seconds: seconds.value(i),
                thumbnails: (thumbs.0.is_valid(i) && thumbs.1.is_valid(i))
                    .then(|| (thumbs.0.value(i).to_vec(), thumbs.1.value(i).to_vec())),
            };
            rows.push(EvaluatedRow { row, protocol: protocols.value(i), lpips_status: status.value(i) });
        }
    }
    Ok(rows)
}
