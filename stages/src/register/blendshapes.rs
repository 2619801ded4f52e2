//! An identity's blendshape set (the neutral and each expression's positions) for export and blending.

use super::*;

/// Why blendshapes could not be read or blended.
#[derive(Debug, thiserror::Error)]
pub enum BlendshapeError {
    #[error("identity {identity} has no blendshape `{name}` (it has: {available})")]
    UnknownTarget { identity: String, name: String, available: String },
    #[error("register has no rows for method `{method}` (it has: {available})")]
    UnknownMethod { method: String, available: String },
    #[error("identity {identity}, expression {expression}: {source}")]
    CorruptMesh { identity: String, expression: String, source: encode::DecodeError },
    #[error(transparent)]
    Table(#[from] table::TableError),
}

/// One identity's corresponded blendshapes for a method: the neutral and, in vocabulary
/// order, every other expression in the neutral's topology.
pub struct BlendshapeSet {
    pub identity: String,
    pub neutral: Mesh,
    pub targets: Vec<(String, Mesh)>,
}

impl BlendshapeSet {
    /// The expressions as glTF morph targets (vocabulary order), for the GLB writers.
    pub fn morph_targets(&self) -> Vec<rhpipe_geometry::gltf_io::MorphTarget> {
        self.targets
            .iter()
            .map(|(name, m)| rhpipe_geometry::gltf_io::MorphTarget {
                name: name.clone(),
                positions: m.positions.clone(),
                normals: m.normals.clone(),
            })
            .collect()
    }

    /// `v(w) = v0 + sum_t w_t (v_t - v0)`, normals recomputed. Unknown names are an error.
    pub fn blend(&self, weights: &[(String, f32)]) -> Result<Mesh, BlendshapeError> {
        let mut positions = self.neutral.positions.clone();
        for (name, w) in weights {
            let (_, target) =
                self.targets.iter().find(|(t, _)| t == name).ok_or_else(|| BlendshapeError::UnknownTarget {
                    identity: self.identity.clone(),
                    name: name.clone(),
                    available: self.targets.iter().map(|(t, _)| t.as_str()).collect::<Vec<_>>().join(", "),
                })?;
            for (p, (t, v0)) in positions.iter_mut().zip(target.positions.iter().zip(&self.neutral.positions)) {
                for k in 0..3 {
                    p[k] += w * (t[k] - v0[k]);
                }
            }
        }
        Ok(self.neutral.with_positions(positions))
    }
}

/// The blendshape sets of `method` in `register`'s output (corresponded rows only),
/// identities sorted, targets in `vocabulary` order.
pub fn blendshape_sets(
    output: &[RecordBatch],
    method: &str,
    vocabulary: &rhpipe_engine::Vocabulary,
) -> Result<Vec<BlendshapeSet>, BlendshapeError> {
    let mut by_identity: BTreeMap<String, BTreeMap<String, Mesh>> = BTreeMap::new();
    let mut methods = std::collections::BTreeSet::new();
    for row in Registered::read(output)? {
        let Registered { identity, expression, method: row_method, .. } = row;
        methods.insert(row_method.to_string());
        let Some(bytes) = row.mesh.filter(|_| row_method == method && row.corresponded) else { continue };
        let mesh = encode::decode(bytes).map_err(|source| BlendshapeError::CorruptMesh {
            identity: identity.to_string(),
            expression: expression.to_string(),
            source,
        })?;
        by_identity.entry(identity.to_string()).or_default().insert(expression.to_string(), mesh);
    }
    if !methods.contains(method) {
        let available = methods.into_iter().collect::<Vec<_>>().join(", ");
        return Err(BlendshapeError::UnknownMethod { method: method.to_string(), available });
    }
    let mut sets = Vec::new();
    for (identity, mut meshes) in by_identity {
        let Some(neutral) = meshes.remove(&vocabulary.neutral) else { continue };
        let targets = vocabulary.expressions.iter().filter_map(|e| meshes.remove(e).map(|m| (e.clone(), m))).collect();
        sets.push(BlendshapeSet { identity, neutral, targets });
    }
    Ok(sets)
}
