//! The training identities' data: read from the cache when a step picks them.

use super::{TrainError, UnreadableMesh};
use crate::mesh_rows::MeshAt;
use crate::register::Pending;
use crate::voxelize::VoxelRow;
use rayon::prelude::*;
use rhpipe_engine::arrow::datatypes::ToByteSlice;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::streamed::StreamedColumn;
use rhpipe_reghead::neighbourhood::TokenField;
use rhpipe_reghead::training_set::{Shape, TrainingSet};
use rhpipe_reghead::RegHeadError;
use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};

/// BLAKE3 of the training identities' meshes and voxel tokens (a resumed run must train
/// on the same data as the one it continues), and the meshes that do not decode (left out,
/// as `register` leaves them out). Every mesh is read once here, a few at a time.
pub(super) fn data_digest(
    align: &[RecordBatch],
    meshes: &StreamedColumn,
    voxelize: &[RecordBatch],
    wanted: &BTreeSet<&str>,
) -> Result<(String, BTreeSet<(String, String)>), TrainError> {
    let mut hasher = blake3::Hasher::new();
    let mut unreadable = BTreeSet::new();
    let rows = crate::align::AlignedTransform::read(align)?;
    let rows: Vec<_> = rows
        .into_iter()
        .zip(MeshAt::of_rows(align, Some(meshes))?)
        .filter(|(row, mesh)| wanted.contains(row.identity) && mesh.is_some())
        .collect();
    // In table order, 32 meshes read and decoded at a time.
    for chunk in rows.chunks(32) {
        let read: Vec<_> = chunk
            .par_iter()
            .map(|(row, mesh)| {
                let bytes = mesh.map(MeshAt::bytes).transpose().map_err(|source| UnreadableMesh {
                    identity: row.identity.to_string(),
                    expression: row.expression.to_string(),
                    source,
                })?;
                let decodes = bytes.as_deref().is_some_and(|b| rhpipe_geometry::encode::decode(b).is_ok());
                Ok::<_, UnreadableMesh>((bytes, decodes))
            })
            .collect::<Result<_, _>>()?;
        for ((row, _), (bytes, decodes)) in chunk.iter().zip(read) {
            if let Some(bytes) = bytes {
                hasher.update(&bytes);
            }
            if !decodes {
                tracing::warn!("identity {}, expression {}: aligned mesh unreadable", row.identity, row.expression);
                unreadable.insert((row.identity.to_string(), row.expression.to_string()));
            }
        }
    }
    // Per batch, the voxels of its rows, then their features, then their regions.
    for batch in voxelize {
        let rows = VoxelRow::read(std::slice::from_ref(batch))?;
        let rows: Vec<_> = rows.iter().filter(|r| wanted.contains(r.identity)).collect();
        // The values' bytes as Arrow stores them (no copy).
        rows.iter().for_each(|r| {
            hasher.update(r.voxels.to_byte_slice());
        });
        rows.iter().for_each(|r| {
            hasher.update(r.features.to_byte_slice());
        });
        rows.iter().for_each(|r| {
            hasher.update(r.seg.to_byte_slice());
        });
    }
    Ok((hasher.finalize().to_hex()[..16].to_string(), unreadable))
}

/// One expression of a training identity: its mesh in the cache and its voxel row's
/// columns.
struct CachedShape<'a> {
    expression: &'a str,
    mesh: MeshAt<'a>,
    voxels: &'a [u32],
    features: &'a [f32],
    seg: &'a [f32],
}

/// The training identities as a step reads them: the aligned meshes from the cache
/// (`align`'s streamed `mesh`), the voxel tokens from `voxelize`'s rows, when a step picks
/// the identity: training holds one identity's meshes at a time.
pub(super) struct CachedSet<'a> {
    identities: Vec<(String, CachedShape<'a>, Vec<CachedShape<'a>>)>,
    segmentation: bool,
}

impl<'a> CachedSet<'a> {
    /// The `identities` (sorted) that have a readable neutral with voxels and at least one
    /// such target; every one's features must be `geometry`.
    pub(super) fn new(
        identities: &[String],
        pending: BTreeMap<&'a str, Pending<'a>>,
        unreadable: &BTreeSet<(String, String)>,
        neutral: &str,
        segmentation: bool,
    ) -> Result<CachedSet<'a>, TrainError> {
        let mut set = CachedSet { identities: Vec::new(), segmentation };
        let mut pending = pending;
        for id in identities {
            let Some(p) = pending.remove(id.as_str()) else { continue };
            if p.feature_source != "geometry" {
                return Err(TrainError::NotGeometry { identity: id.clone(), features: p.feature_source.to_string() });
            }
            // By expression, as `register` keys them (the last row of an expression).
            let fields: BTreeMap<&str, &VoxelRow> = p.fields.iter().map(|r| (r.expression, r)).collect();
            let mut shapes: BTreeMap<&str, CachedShape> = BTreeMap::new();
            for (expression, mesh) in p.meshes {
                if unreadable.contains(&(id.clone(), expression.to_string())) {
                    continue;
                }
                if let Some(row) = fields.get(expression) {
                    let (voxels, features, seg) = (row.voxels, row.features, row.seg);
                    shapes.insert(expression, CachedShape { expression, mesh, voxels, features, seg });
                }
            }
            let Some(neutral_shape) = shapes.remove(neutral) else { continue };
            let targets: Vec<CachedShape> = shapes.into_values().collect();
            if !targets.is_empty() {
                set.identities.push((id.clone(), neutral_shape, targets));
            }
        }
        Ok(set)
    }

    fn shape(&self, identity: &str, shape: &CachedShape) -> Result<Shape<'static>, RegHeadError> {
        let mesh = shape.mesh.decode().map_err(|source| {
            RegHeadError::Data(Box::new(UnreadableMesh {
                identity: identity.to_string(),
                expression: shape.expression.to_string(),
                source,
            }))
        })?;
        let field = TokenField::new(shape.voxels, shape.features, shape.seg, self.segmentation);
        Ok(Shape { mesh: Cow::Owned(mesh), field: Cow::Owned(field) })
    }
}

impl TrainingSet for CachedSet<'_> {
    fn len(&self) -> usize {
        self.identities.len()
    }
    fn name(&self, i: usize) -> &str {
        &self.identities[i].0
    }
    fn targets(&self, i: usize) -> usize {
        self.identities[i].2.len()
    }
    fn neutral(&self, i: usize) -> Result<Shape<'_>, RegHeadError> {
        let (name, neutral, _) = &self.identities[i];
        self.shape(name, neutral)
    }
    fn target(&self, i: usize, t: usize) -> Result<Shape<'_>, RegHeadError> {
        let (name, _, targets) = &self.identities[i];
        self.shape(name, &targets[t])
    }
}
