//! Where a stage finds an upstream row's mesh (`RHM1`): in the cache, read when the stage
//! works on it — a stage that declares `("<upstream>", "mesh")` in `Stage::UPSTREAM_STREAMED`
//! holds the meshes it is working on, not every mesh of its shard's identities (and
//! methods) — or in the batches at hand, for an analysis over whole tables read from the
//! cache (`train::registration_losses`).

use crate::table;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::streamed::StreamedColumn;
use rhpipe_geometry::{encode, Mesh};
use std::collections::BTreeMap;

/// The column of an upstream table that holds its rows' meshes (`RHM1`), the one a stage
/// streams from the cache (`Stage::UPSTREAM_STREAMED`).
pub const MESH: &str = "mesh";

crate::table_row! {
    /// The `mesh` column of a table that has one (`align`'s, `register`'s), held in the batch.
    struct HeldMesh<'a> {
        mesh: Option<&'a [u8]>,
    }
}

/// Why an upstream row's mesh could not be had.
#[derive(Debug, thiserror::Error)]
pub enum MeshReadError {
    #[error("no `{0}` in the cache's row")]
    Null(String),
    #[error("reading the cache: {0}")]
    Cache(rhpipe_engine::EngineError),
    #[error(transparent)]
    Decode(#[from] encode::DecodeError),
}

/// Where an upstream row's mesh is: in the batches at hand, or in the cache (the batch and
/// row of the stage's upstream batches whose `mesh` the engine reads when asked).
#[derive(Clone, Copy)]
pub enum MeshAt<'a> {
    Held(&'a [u8]),
    /// The column, the batch and the row.
    Streamed(&'a StreamedColumn, usize, usize),
}

impl<'a> MeshAt<'a> {
    /// Each row's mesh of `batches`, in order: from their `mesh` column (`None` where it is
    /// null), or from `streamed` (every row: the caller knows which rows have none).
    pub fn of_rows(
        batches: &'a [RecordBatch],
        streamed: Option<&'a StreamedColumn>,
    ) -> Result<Vec<Option<MeshAt<'a>>>, table::TableError> {
        let mut out = Vec::new();
        for (b, batch) in batches.iter().enumerate() {
            match streamed {
                Some(column) => out.extend((0..batch.num_rows()).map(|row| Some(MeshAt::Streamed(column, b, row)))),
                None => out.extend(
                    HeldMesh::read(std::slice::from_ref(batch))?.into_iter().map(|row| row.mesh.map(MeshAt::Held)),
                ),
            }
        }
        Ok(out)
    }

    /// The encoded mesh; an error if the cache cannot be read.
    pub fn bytes(self) -> Result<std::borrow::Cow<'a, [u8]>, MeshReadError> {
        match self {
            MeshAt::Held(bytes) => Ok(bytes.into()),
            MeshAt::Streamed(column, batch, row) => match column.value(batch, row) {
                Ok(Some(bytes)) => Ok(bytes.into()),
                Ok(None) => Err(MeshReadError::Null(column.name().to_string())),
                Err(e) => Err(MeshReadError::Cache(e)),
            },
        }
    }

    /// The mesh, read and decoded.
    pub fn decode(self) -> Result<Mesh, MeshReadError> {
        Ok(encode::decode(&self.bytes()?)?)
    }
}

/// Each (identity, expression)'s mesh of a table with `identity`, `expression` and a
/// non-null `mesh` (`align`'s), held or `streamed`.
pub fn by_item<'a>(
    batches: &'a [RecordBatch],
    streamed: Option<&'a StreamedColumn>,
) -> Result<BTreeMap<(&'a str, &'a str), MeshAt<'a>>, table::TableError> {
    let rows = crate::align::AlignedTransform::read(batches)?;
    let mut out = BTreeMap::new();
    for (row, mesh) in rows.into_iter().zip(MeshAt::of_rows(batches, streamed)?) {
        if let Some(mesh) = mesh {
            out.insert((row.identity, row.expression), mesh);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_held_mesh_is_the_streamed_column() {
        assert_eq!(super::HeldMesh::COLUMNS, [super::MESH]);
        assert!(crate::align::AlignedMesh::COLUMNS.contains(&super::MESH));
        assert!(crate::register::Registered::COLUMNS.contains(&super::MESH));
    }
}
