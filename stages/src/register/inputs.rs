//! An identity's inputs from upstream (aligned meshes, voxel tokens, the reconstructions' digests), gathered undecoded.

use super::*;

/// One identity's aligned inputs.
#[derive(Default)]
pub(crate) struct RegistrationInputs {
    pub(crate) meshes: BTreeMap<String, Mesh>,
    /// The neutral's input -> canonical transform (column-major 4x4).
    pub(crate) neutral_transform: Option<[f64; 16]>,
    /// Per expression: the voxel features (8 channels) and segmentation (eye, mouth).
    pub(crate) fields: BTreeMap<String, (VoxelField, VoxelField)>,
    /// `voxelize`'s `feature_source` of the neutral: `geometry` or `latent`.
    pub(crate) feature_source: String,
    /// Per expression, the SHA-256 of the imported reconstruction file (`import`'s
    /// `sha256`): what a ground truth must have been made for.
    pub(crate) reconstructions: BTreeMap<String, String>,
}

/// Per identity, per expression: the SHA-256 of the reconstruction `import` read.
pub(crate) fn reconstruction_digests(
    import: &[RecordBatch],
) -> Result<BTreeMap<String, BTreeMap<String, String>>, table::TableError> {
    let mut out: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    for row in crate::import::ImportedDigest::read(import)? {
        out.entry(row.identity.to_string()).or_default().insert(row.expression.to_string(), row.sha256.to_string());
    }
    Ok(out)
}

/// One identity's upstream rows, not yet decoded: [`Pending::decode`] makes its [`RegistrationInputs`]
/// when the identity is worked on, so a shard holds the decoded meshes and voxel fields of
/// the identities being registered, not all of its identities'.
#[derive(Default)]
pub(crate) struct Pending<'a> {
    pub(crate) identity: &'a str,
    /// (expression, its aligned mesh)
    pub(crate) meshes: Vec<(&'a str, MeshAt<'a>)>,
    pub(super) neutral_transform: Option<[f64; 16]>,
    pub(crate) fields: Vec<crate::voxelize::VoxelRow<'a>>,
    pub(crate) feature_source: &'a str,
}

impl Pending<'_> {
    pub(crate) fn decode(&self) -> RegistrationInputs {
        let mut inputs = RegistrationInputs {
            neutral_transform: self.neutral_transform,
            feature_source: self.feature_source.to_string(),
            ..RegistrationInputs::default()
        };
        for (expression, mesh) in &self.meshes {
            // An unreadable mesh is missing (the identity's rejection says so).
            match mesh.decode() {
                Ok(mesh) => _ = inputs.meshes.insert(expression.to_string(), mesh),
                Err(e) => {
                    tracing::warn!("identity {}, expression {expression}: aligned mesh unreadable: {e}", self.identity)
                }
            }
        }
        for row in &self.fields {
            inputs.fields.insert(
                row.expression.to_string(),
                (
                    VoxelField::new(row.voxels, row.features.to_vec(), 8),
                    VoxelField::new(row.voxels, row.seg.to_vec(), 2),
                ),
            );
        }
        inputs
    }
}

/// Gathers every identity's aligned meshes (held in `align`, or `streamed`), transforms and
/// voxel rows, undecoded.
pub(crate) fn gather_inputs<'a>(
    align: &'a [RecordBatch],
    streamed: Option<&'a StreamedColumn>,
    voxelize: &'a [RecordBatch],
    neutral: &str,
) -> Result<BTreeMap<&'a str, Pending<'a>>, table::TableError> {
    let mut by_identity: BTreeMap<&str, Pending> = BTreeMap::new();
    let rows = crate::align::AlignedTransform::read(align)?;
    for (row, mesh) in rows.into_iter().zip(MeshAt::of_rows(align, streamed)?) {
        let pending =
            by_identity.entry(row.identity).or_insert_with(|| Pending { identity: row.identity, ..Pending::default() });
        pending.meshes.extend(mesh.map(|m| (row.expression, m)));
        if row.expression == neutral {
            pending.neutral_transform = <[f64; 16]>::try_from(row.transform).ok();
        }
    }
    for row in crate::voxelize::VoxelRow::read(voxelize)? {
        let Some(pending) = by_identity.get_mut(row.identity) else { continue };
        if row.expression == neutral {
            pending.feature_source = row.feature_source;
        }
        pending.fields.push(row);
    }
    Ok(by_identity)
}
