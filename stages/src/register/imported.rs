//! Imported methods: predictions made elsewhere, read per item and scored where corresponded.

use super::*;

/// Why an imported prediction could not be read (the row's `problem`).
#[derive(Debug, thiserror::Error)]
pub(super) enum ImportedError {
    #[error("identity {identity}, expression {expression}: no prediction at {}", path.display())]
    Missing { identity: String, expression: String, path: PathBuf },
    #[error("identity {identity}, expression {expression}: {source}")]
    Unreadable { identity: String, expression: String, source: rhpipe_geometry::MeshError },
}

/// Reads an imported prediction; `Err` is the row's `problem`.
pub(super) fn read_imported(pattern: &str, identity: &str, expression: &str) -> Result<Mesh, ImportedError> {
    let path = PathBuf::from(pattern.replace("{identity}", identity).replace("{expression}", expression));
    let (identity, expression) = (identity.to_string(), expression.to_string());
    if !path.is_file() {
        return Err(ImportedError::Missing { identity, expression, path });
    }
    rhpipe_geometry::read_mesh(&path).map(|(m, _)| m).map_err(|source| ImportedError::Unreadable {
        identity,
        expression,
        source,
    })
}

/// An imported method's rows: each expression's file read (a problem recorded in its row,
/// not a rejection), scored where it shares the neutral's topology. `Err`: the method has no
/// configured pattern.
pub(super) fn imported_rows(
    config: &RegisterConfig,
    name: &str,
    item: &Item,
    neutral: &Mesh,
    gt: &dyn Fn(&str, &[Vec3]) -> Option<[Option<f32>; 3]>,
) -> Result<Vec<Row>, RegisterError> {
    let pattern = config.imported.get(name).ok_or_else(|| RegisterError::UnknownMethod(name.to_string()))?;
    Ok(item
        .expressions
        .iter()
        .map(|e| {
            let t = Instant::now();
            let row = match read_imported(pattern, &item.identity, e) {
                Ok(mesh) => {
                    let corresponded = neutral.shares_topology_with(&mesh);
                    let error = if corresponded { gt(e, &mesh.positions) } else { None };
                    Row { corresponded, mesh: Some(mesh), gt: error, ..Row::default() }
                }
                Err(problem) => {
                    tracing::warn!("{problem}");
                    Row { problem: Some(problem.to_string()), ..Row::default() }
                }
            };
            Row { expression: e.clone(), method: name.to_string(), seconds: t.elapsed().as_secs_f64(), ..row }
        })
        .collect())
}
