//! Small helpers for reading upstream columns and building output columns.

use rhpipe_engine::arrow::array::{
    Array, ArrayRef, ArrowPrimitiveType, BinaryArray, GenericListArray, PrimitiveArray, StringArray,
};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("upstream table lacks column `{0}` of the expected type")]
    MissingColumn(String),
    #[error("cannot build the output table: {0}")]
    Build(String),
}

/// A typed column of an upstream batch.
pub fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str) -> Result<&'a T, TableError> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| TableError::MissingColumn(name.to_string()))
}

/// A list column type with nullable items (what pyarrow and polars write).
pub fn list_of(item: arrow::datatypes::DataType) -> arrow::datatypes::DataType {
    arrow::datatypes::DataType::List(Arc::new(arrow::datatypes::Field::new("item", item, true)))
}

pub fn strings<'a>(values: impl Iterator<Item = Option<&'a str>>) -> ArrayRef {
    Arc::new(values.collect::<StringArray>())
}

/// A binary column. Arrow's binary arrays address their bytes with 32-bit offsets, so one
/// column of one shard holds at most 2 GiB (about 200 identities' meshes at ~1 MB each): more is an
/// error saying what to do, not the panic Arrow's builder would give.
pub fn binaries<'a>(values: impl Iterator<Item = Option<&'a [u8]>> + Clone) -> Result<ArrayRef, TableError> {
    let bytes: usize = values.clone().map(|v| v.map_or(0, <[u8]>::len)).sum();
    if bytes > i32::MAX as usize {
        return Err(TableError::Build(format!("a binary column of this shard would hold {:.2} GiB, over the 2 GiB an Arrow binary column can: run with at least {} times as many shards (`shards=N`; a global stage has one shard: hold less in it, e.g. fewer `report.sheets`)", bytes as f64 / (1u64 << 30) as f64, bytes.div_ceil(i32::MAX as usize))));
    }
    Ok(Arc::new(values.collect::<BinaryArray>()))
}

/// Splits per-item outcomes into the accepted rows (each outcome may hold several, e.g. a
/// `Vec` of rows or a single row) and the rejections, keeping their order.
pub fn split_outcomes<R: IntoIterator>(
    outcomes: impl IntoIterator<Item = Result<R, rhpipe_engine::Rejection>>,
) -> (Vec<R::Item>, Vec<rhpipe_engine::Rejection>) {
    let mut rows = Vec::new();
    let mut rejections = Vec::new();
    for outcome in outcomes {
        match outcome {
            Ok(r) => rows.extend(r),
            Err(rejection) => rejections.push(rejection),
        }
    }
    (rows, rejections)
}

/// `RecordBatch::try_new` with the stage's error type.
pub fn batch(schema: arrow::datatypes::SchemaRef, columns: Vec<ArrayRef>) -> Result<RecordBatch, TableError> {
    RecordBatch::try_new(schema, columns).map_err(|e| TableError::Build(e.to_string()))
}

/// The values of a list column's row `i`, borrowed from the batch (no copy).
pub fn list_values<'a, T: ArrowPrimitiveType>(
    list: &'a GenericListArray<i32>,
    name: &str,
    i: usize,
) -> Result<&'a [T::Native], TableError> {
    let values = list
        .values()
        .as_any()
        .downcast_ref::<PrimitiveArray<T>>()
        .ok_or_else(|| TableError::MissingColumn(name.to_string()))?;
    let offsets = list.value_offsets();
    Ok(&values.values()[offsets[i] as usize..offsets[i + 1] as usize])
}

#[cfg(test)]
mod tests {
    /// Over 2 GiB in one binary column is an error naming the way out, not a panic (the
    /// bytes are one shared buffer: nothing is allocated but the offsets' count).
    #[test]
    fn a_binary_column_over_two_gib_is_an_error() {
        let chunk = vec![0u8; 1 << 28];
        let err = super::binaries(std::iter::repeat_n(Some(chunk.as_slice()), 9)).expect_err("2.25 GiB must not fit");
        assert!(
            err.to_string().contains("at least 2 times as many shards (`shards=N`; a global stage has one shard"),
            "{err}"
        );
        assert_eq!(super::binaries(std::iter::repeat_n(Some(chunk.as_slice()), 2)).unwrap().len(), 2);
    }
}
