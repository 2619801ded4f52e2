//! An identity's inputs from upstream, gathered undecoded (meshes are read when rendered).

use super::*;

/// One identity's inputs from upstream, its meshes not yet read or decoded ([`MeshAt`]):
/// each is read and decoded when it is rendered, so an identity's meshes do not pile up
/// with its methods, nor a shard's with its identities.
#[derive(Default)]
pub(super) struct EvaluationInputs<'a> {
    pub(super) targets: BTreeMap<String, MeshAt<'a>>,
    pub(super) seg: BTreeMap<String, VoxelField>,
    /// method -> its predictions
    pub(super) predictions: BTreeMap<String, Predictions<'a>>,
}

/// A method's predictions: expression -> (prediction, corresponded, identity_seconds).
pub(super) type Predictions<'a> = BTreeMap<String, (MeshAt<'a>, bool, f64)>;

/// `evaluate`'s upstream tables, with `align`'s and `register`'s meshes streamed.
pub(super) struct Upstream<'a> {
    pub(super) register: &'a [RecordBatch],
    pub(super) align: &'a [RecordBatch],
    pub(super) voxelize: &'a [RecordBatch],
    /// `register`'s and `align`'s `mesh`.
    pub(super) streamed: [&'a StreamedColumn; 2],
}

pub(super) fn gather<'a>(upstream: &Upstream<'a>) -> Result<BTreeMap<String, EvaluationInputs<'a>>, table::TableError> {
    let mut out: BTreeMap<String, EvaluationInputs> = BTreeMap::new();
    for ((identity, expression), mesh) in mesh_rows::by_item(upstream.align, Some(upstream.streamed[1]))? {
        out.entry(identity.to_string()).or_default().targets.insert(expression.to_string(), mesh);
    }
    for row in crate::voxelize::RegionRow::read(upstream.voxelize)? {
        out.entry(row.identity.to_string())
            .or_default()
            .seg
            .insert(row.expression.to_string(), VoxelField::new(row.voxels, row.seg.to_vec(), 2));
    }
    let mut predictions = MeshAt::of_rows(upstream.register, Some(upstream.streamed[0]))?.into_iter();
    for (row, mesh) in crate::register::Outcome::read(upstream.register)?.into_iter().zip(predictions.by_ref()) {
        if let Some(mesh) = mesh.filter(|_| row.problem.is_none()) {
            let by_method = out.entry(row.identity.to_string()).or_default().predictions.entry(row.method.to_string());
            by_method.or_default().insert(row.expression.to_string(), (mesh, row.corresponded, row.identity_seconds));
        }
    }
    Ok(out)
}
