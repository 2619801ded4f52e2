//! A stage's table in one declaration ([`table_row!`]: the row type, and from it the schema,
//! the one reader and the one writer), and the column helpers the stages share.

mod cell;
pub use cell::Cell;

/// Declares a table's row: a struct of [`Cell`]s, one per column, named as its column, in
/// the table's order. From that one list come `Row::COLUMNS`, `Row::schema()` (the stage's
/// output schema), `Row::read(&batches)` (the one reader: every row, borrowed from the
/// batches, an error naming a missing or mistyped column) and `Row::write(&rows)` (the
/// stage's output batch).
///
/// A consumer that reads some of a table's columns (a streamed `mesh` is not in the
/// batches) declares a projection: `struct Key<'a> projects Full<'a> { ... }` with fields
/// of the full row, checked at compile time (name and type) by the `From<&Full>` it gets.
#[macro_export]
macro_rules! table_row {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident<$lt:lifetime> projects $full:ident<$full_lt:lifetime> {
            $( $(#[$field_meta:meta])* $field_vis:vis $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $crate::table_row! {
            $(#[$meta])*
            $vis struct $name<$lt> {
                $( $(#[$field_meta])* $field_vis $field: $ty ),*
            }
        }

        impl<$lt> From<&$full<$full_lt>> for $name<$lt> {
            fn from(row: &$full<$full_lt>) -> Self {
                Self { $( $field: row.$field ),* }
            }
        }
    };
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident<$lt:lifetime> {
            $( $(#[$field_meta:meta])* $field_vis:vis $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        $vis struct $name<$lt> {
            $( $(#[$field_meta])* $field_vis $field: $ty ),*
        }

        impl<$lt> $name<$lt> {
            /// The table's columns, in order.
            #[allow(dead_code)]
            pub const COLUMNS: &'static [&'static str] = &[$(stringify!($field)),*];

            /// The table's Arrow schema.
            #[allow(dead_code)]
            pub fn schema() -> $crate::table::SchemaRef {
                ::std::sync::Arc::new($crate::table::Schema::new(vec![$(
                    $crate::table::Field::new(
                        stringify!($field),
                        <$ty as $crate::table::Cell<$lt>>::data_type(),
                        <$ty as $crate::table::Cell<$lt>>::NULLABLE,
                    )
                ),*]))
            }

            /// Every row of the batches, borrowed from them.
            #[allow(dead_code)]
            pub fn read(batches: &$lt [$crate::table::RecordBatch]) -> Result<Vec<Self>, $crate::table::TableError> {
                let mut rows = Vec::new();
                for batch in batches {
                    $(
                        let $field = batch
                            .column_by_name(stringify!($field))
                            .and_then(<$ty as $crate::table::Cell<$lt>>::column)
                            .ok_or_else(|| $crate::table::TableError::MissingColumn(stringify!($field).to_string()))?;
                    )*
                    rows.extend((0..batch.num_rows()).map(|i| Self {
                        $( $field: <$ty as $crate::table::Cell<$lt>>::get($field, i) ),*
                    }));
                }
                Ok(rows)
            }

            /// The batch of these rows, in the table's schema.
            #[allow(dead_code)]
            pub fn write(rows: &[Self]) -> Result<$crate::table::RecordBatch, $crate::table::TableError> {
                $crate::table::batch(Self::schema(), vec![$(
                    <$ty as $crate::table::Cell<$lt>>::build(rows.iter().map(|row| Some(&row.$field)))?
                ),*])
            }
        }
    };
}

table_row! {
    /// The identity of each row of any stage's table (the engine's `IDENTITY_COLUMN`).
    pub struct IdentityOf<'a> {
        pub identity: &'a str,
    }
}

pub use rhpipe_engine::arrow::datatypes::{DataType, Field, Schema, SchemaRef};
pub use rhpipe_engine::arrow::record_batch::RecordBatch;

use rhpipe_engine::arrow::array::{ArrayRef, BinaryArray};
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("upstream table lacks column `{0}` of the expected type")]
    MissingColumn(String),
    #[error("cannot build the output table: {0}")]
    Build(String),
}

/// A list column type with nullable items (what pyarrow and polars write).
pub fn list_of(item: DataType) -> DataType {
    DataType::List(Arc::new(Field::new("item", item, true)))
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
pub fn batch(schema: SchemaRef, columns: Vec<ArrayRef>) -> Result<RecordBatch, TableError> {
    RecordBatch::try_new(schema, columns).map_err(|e| TableError::Build(e.to_string()))
}

#[cfg(test)]
mod tests {
    /// Over 2 GiB in one binary column is an error naming the way out, not a panic (the
    /// bytes are one shared buffer: nothing is allocated but the offsets' count).
    #[test]
    fn identity_of_reads_the_engines_identity_column() {
        assert_eq!(super::IdentityOf::COLUMNS, [rhpipe_engine::IDENTITY_COLUMN]);
    }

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
