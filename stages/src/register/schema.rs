//! `register`'s output table: its columns, the row the stage writes and the readers of its scores and predictions.

use super::*;

pub fn output_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("identity", DataType::Utf8, false),
        Field::new("expression", DataType::Utf8, false),
        Field::new("method", DataType::Utf8, false),
        Field::new("corresponded", DataType::Boolean, false),
        Field::new("vertices", DataType::UInt32, false),
        Field::new("mesh", DataType::Binary, true),
        Field::new("anchors", table::list_of(DataType::Float32), true),
        Field::new("transforms", table::list_of(DataType::Float32), true),
        Field::new("seconds", DataType::Float64, false),
        Field::new("identity_seconds", DataType::Float64, false),
        Field::new("gt_error", DataType::Float32, true),
        Field::new("gt_error_eye", DataType::Float32, true),
        Field::new("gt_error_mouth", DataType::Float32, true),
        Field::new("trained_on", DataType::Boolean, true),
        Field::new("problem", DataType::Utf8, true),
    ]))
}

/// A row of `register`'s table as its consumers read it (the columns they use), borrowed.
pub struct Prediction<'a> {
    /// Which row it is, and its scores.
    pub score: Score<'a>,
    /// Whether the mesh is in vertex correspondence with the method's neutral.
    pub corresponded: bool,
    /// `RHM1` encoding; `None` when the method produced nothing (see `problem`).
    pub mesh: Option<&'a [u8]>,
}

/// A row's scores, as the summary and the report read them (no meshes).
pub struct Score<'a> {
    pub identity: &'a str,
    pub expression: &'a str,
    pub method: &'a str,
    /// The method's time for the whole identity.
    pub identity_seconds: f64,
    /// Mean distance to the ground truth: overall, eye, mouth (`gt_error*`; null without it).
    pub gt_error: [Option<f32>; 3],
    /// Whether a learned method was trained on this identity (null for the others).
    pub trained_on: Option<bool>,
}

/// The columns [`read_scores`] needs: a projection that skips the meshes.
pub const SCORE_COLUMNS: &[&str] = &[
    "identity",
    "expression",
    "method",
    "identity_seconds",
    "gt_error",
    "gt_error_eye",
    "gt_error_mouth",
    "trained_on",
];

/// The reader of `register`'s scores ([`SCORE_COLUMNS`] suffice).
pub fn read_scores(batches: &[RecordBatch]) -> Result<Vec<Score<'_>>, table::TableError> {
    let mut rows = Vec::new();
    for b in batches {
        let (ids, exprs, methods) = (
            column::<StringArray>(b, "identity")?,
            column::<StringArray>(b, "expression")?,
            column::<StringArray>(b, "method")?,
        );
        let seconds = column::<Float64Array>(b, "identity_seconds")?;
        let errors = [
            column::<Float32Array>(b, "gt_error")?,
            column::<Float32Array>(b, "gt_error_eye")?,
            column::<Float32Array>(b, "gt_error_mouth")?,
        ];
        let trained = column::<BooleanArray>(b, "trained_on")?;
        rows.extend((0..b.num_rows()).map(|i| Score {
            identity: ids.value(i),
            expression: exprs.value(i),
            method: methods.value(i),
            identity_seconds: seconds.value(i),
            gt_error: errors.map(|e| e.is_valid(i).then(|| e.value(i))),
            trained_on: trained.is_valid(i).then(|| trained.value(i)),
        }));
    }
    Ok(rows)
}

/// The reader of `register`'s predictions (its meshes); [`read_scores`] reads its scores.
pub fn read(batches: &[RecordBatch]) -> Result<Vec<Prediction<'_>>, table::TableError> {
    let mut rows = Vec::new();
    for b in batches {
        let (corresponded, meshes) = (column::<BooleanArray>(b, "corresponded")?, column::<BinaryArray>(b, "mesh")?);
        let scores = read_scores(std::slice::from_ref(b))?.into_iter().enumerate();
        rows.extend(scores.map(|(i, score)| Prediction {
            score,
            corresponded: corresponded.value(i),
            mesh: meshes.is_valid(i).then(|| meshes.value(i)),
        }));
    }
    Ok(rows)
}

#[derive(Default)]
pub(super) struct Row {
    pub(super) expression: String,
    pub(super) method: String,
    pub(super) corresponded: bool,
    pub(super) mesh: Option<Mesh>,
    /// `mesh` as the table holds it, and its vertex count ([`Row::encoded`]).
    pub(super) encoded: Option<(Vec<u8>, u32)>,
    pub(super) anchors: Option<Vec<f32>>,
    pub(super) transforms: Option<Vec<f32>>,
    pub(super) seconds: f64,
    pub(super) identity_seconds: f64,
    pub(super) gt: Option<[Option<f32>; 3]>,
    pub(super) trained_on: Option<bool>,
    pub(super) problem: Option<String>,
}

impl Row {
    /// The row with its mesh encoded (`RHM1`) in place of the decoded one: done as each
    /// identity finishes, a shard's predictions are held at their table's size until the
    /// table is built (a decoded mesh carries the neutral's texture).
    pub(super) fn encoded(mut self) -> Row {
        self.encoded = self.mesh.take().map(|m| (encode::encode(&m), m.positions.len() as u32));
        self
    }
}

pub(super) fn f32_lists(rows: &[(String, Row)], pick: impl Fn(&Row) -> Option<&Vec<f32>>) -> ArrayRef {
    let mut builder = ListBuilder::new(Float32Builder::new());
    for (_, r) in rows {
        match pick(r) {
            Some(values) => {
                builder.values().append_slice(values);
                builder.append(true);
            }
            None => builder.append(false),
        }
    }
    Arc::new(builder.finish())
}
