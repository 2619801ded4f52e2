//! Small helpers for reading upstream columns and building output columns.

use rhpipe_engine::arrow::array::{Array, ArrayRef, ArrowPrimitiveType, BinaryArray, GenericListArray, PrimitiveArray, StringArray};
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
    batch.column_by_name(name).and_then(|c| c.as_any().downcast_ref::<T>()).ok_or_else(|| TableError::MissingColumn(name.to_string()))
}

/// A list column type with nullable items (what pyarrow and polars write).
pub fn list_of(item: rhpipe_engine::arrow::datatypes::DataType) -> rhpipe_engine::arrow::datatypes::DataType {
    rhpipe_engine::arrow::datatypes::DataType::List(Arc::new(rhpipe_engine::arrow::datatypes::Field::new("item", item, true)))
}

pub fn strings<'a>(values: impl Iterator<Item = Option<&'a str>>) -> ArrayRef {
    Arc::new(values.collect::<StringArray>())
}

pub fn binaries<'a>(values: impl Iterator<Item = Option<&'a [u8]>>) -> ArrayRef {
    Arc::new(values.collect::<BinaryArray>())
}

/// Splits per-item outcomes into the accepted rows (each outcome may hold several, e.g. a
/// `Vec` of rows or a single row) and the rejections, keeping their order.
pub fn split_outcomes<R: IntoIterator>(outcomes: impl IntoIterator<Item = Result<R, rhpipe_engine::Rejection>>) -> (Vec<R::Item>, Vec<rhpipe_engine::Rejection>) {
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
pub fn batch(schema: rhpipe_engine::arrow::datatypes::SchemaRef, columns: Vec<ArrayRef>) -> Result<RecordBatch, TableError> {
    RecordBatch::try_new(schema, columns).map_err(|e| TableError::Build(e.to_string()))
}

/// The values of a list column's row `i`, borrowed from the batch (no copy).
pub fn list_values<'a, T: ArrowPrimitiveType>(list: &'a GenericListArray<i32>, name: &str, i: usize) -> Result<&'a [T::Native], TableError> {
    let values = list.values().as_any().downcast_ref::<PrimitiveArray<T>>().ok_or_else(|| TableError::MissingColumn(name.to_string()))?;
    let offsets = list.value_offsets();
    Ok(&values.values()[offsets[i] as usize..offsets[i + 1] as usize])
}
