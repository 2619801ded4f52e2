//! `register`'s output table: its row, and the projections its consumers read.

use super::*;

crate::table_row! {
    /// A row of `register`'s table (the module's schema), borrowed from the batch.
    pub struct Registered<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub method: &'a str,
        /// Whether the mesh is in vertex correspondence with the method's neutral.
        pub corresponded: bool,
        pub vertices: u32,
        /// `RHM1` encoding; `None` when the method produced nothing (see `problem`).
        pub mesh: Option<&'a [u8]>,
        pub anchors: Option<&'a [f32]>,
        pub transforms: Option<&'a [f32]>,
        pub seconds: f64,
        /// The method's time for the whole identity.
        pub identity_seconds: f64,
        /// Mean distance to the ground truth: overall, eye, mouth (null without it).
        pub gt_error: Option<f32>,
        pub gt_error_eye: Option<f32>,
        pub gt_error_mouth: Option<f32>,
        /// Whether a learned method was trained on this identity (null for the others).
        pub trained_on: Option<bool>,
        pub problem: Option<&'a str>,
    }
}

crate::table_row! {
    /// A row's scores, as the summary and the report read them (no meshes: a consumer loads
    /// [`SCORE_COLUMNS`] only).
    pub struct Score<'a> projects Registered<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub method: &'a str,
        pub identity_seconds: f64,
        pub gt_error: Option<f32>,
        pub gt_error_eye: Option<f32>,
        pub gt_error_mouth: Option<f32>,
        pub trained_on: Option<bool>,
    }
}

/// The columns [`Score`] reads.
pub const SCORE_COLUMNS: &[&str] = Score::COLUMNS;

impl Score<'_> {
    /// The ground-truth errors: overall, eye, mouth.
    pub fn gt_errors(&self) -> [Option<f32>; 3] {
        [self.gt_error, self.gt_error_eye, self.gt_error_mouth]
    }
}

crate::table_row! {
    /// What `evaluate` reads of a row besides its (streamed) mesh.
    pub struct Outcome<'a> projects Registered<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub method: &'a str,
        pub corresponded: bool,
        pub identity_seconds: f64,
        /// A row has a mesh unless it has a problem.
        pub problem: Option<&'a str>,
    }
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
