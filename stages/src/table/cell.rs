//! How a Rust value is stored as one Arrow column: the column's type, reading a row's value
//! back (borrowed from the batch: no copy) and building a column from rows. A table's row
//! type ([`crate::table_row!`]) is a struct whose fields are cells.
//!
//! | cell | Arrow column |
//! |---|---|
//! | `&str` | utf8 |
//! | `&[u8]` | binary (at most 2 GiB per shard's column: [`super::binaries`]) |
//! | `bool`, `u8`, `u32`, `u64`, `f32`, `f64` | boolean, uint8, uint32, uint64, float32, float64 |
//! | `&[f32]`, `&[f64]`, `&[u32]` | list of float32 / float64 / uint32 (items nullable, as pyarrow and polars write them) |
//! | `Option<T>` | T's column, nullable |

use super::TableError;
use rhpipe_engine::arrow::array::{Array, ArrayRef, BinaryArray, BooleanArray, ListArray, PrimitiveArray, StringArray};
use rhpipe_engine::arrow::buffer::{NullBuffer, OffsetBuffer, ScalarBuffer};
use rhpipe_engine::arrow::datatypes::{
    ArrowPrimitiveType, DataType, Field, Float32Type, Float64Type, UInt32Type, UInt64Type, UInt8Type,
};
use std::sync::Arc;

/// A value stored as one Arrow column (see the module's table).
pub trait Cell<'a>: Sized {
    /// Whether the column may hold nulls: only `Option` cells.
    const NULLABLE: bool = false;
    /// The column as read back: the downcast array.
    type Column: Copy;

    fn data_type() -> DataType;
    /// The column of this cell's type; `None` when the array has another type.
    fn column(array: &'a ArrayRef) -> Option<Self::Column>;
    fn is_valid(column: Self::Column, i: usize) -> bool;
    /// Row `i`'s value (a null reads as `Option`'s `None`; other cells read non-null columns).
    fn get(column: Self::Column, i: usize) -> Self;
    /// The column of these values (`None`: null).
    fn build<'r>(values: impl Iterator<Item = Option<&'r Self>> + Clone) -> Result<ArrayRef, TableError>
    where
        Self: 'r;
}

impl<'a, T: Cell<'a>> Cell<'a> for Option<T> {
    const NULLABLE: bool = true;
    type Column = T::Column;

    fn data_type() -> DataType {
        T::data_type()
    }
    fn column(array: &'a ArrayRef) -> Option<Self::Column> {
        T::column(array)
    }
    fn is_valid(column: Self::Column, i: usize) -> bool {
        T::is_valid(column, i)
    }
    fn get(column: Self::Column, i: usize) -> Self {
        T::is_valid(column, i).then(|| T::get(column, i))
    }
    fn build<'r>(values: impl Iterator<Item = Option<&'r Self>> + Clone) -> Result<ArrayRef, TableError>
    where
        Self: 'r,
    {
        T::build(values.map(|v| v.and_then(Option::as_ref)))
    }
}

/// The cells stored in one array each (strings, bytes, booleans, numbers): the same impl
/// but for the array type, and the builder (`collect`, or `binaries` with its 2 GiB check).
macro_rules! array_cells {
    ($($cell:ty => $array:ty, $data_type:expr, $build:ident;)*) => {$(
        impl<'a> Cell<'a> for $cell {
            type Column = &'a $array;

            fn data_type() -> DataType {
                $data_type
            }
            fn column(array: &'a ArrayRef) -> Option<Self::Column> {
                array.as_any().downcast_ref()
            }
            fn is_valid(column: Self::Column, i: usize) -> bool {
                column.is_valid(i)
            }
            fn get(column: Self::Column, i: usize) -> Self {
                column.value(i)
            }
            fn build<'r>(values: impl Iterator<Item = Option<&'r Self>> + Clone) -> Result<ArrayRef, TableError>
            where
                Self: 'r,
            {
                array_cells!(@$build $array, values.map(|v| v.copied()))
            }
        }
    )*};
    (@collect $array:ty, $values:expr) => {
        Ok(Arc::new($values.collect::<$array>()))
    };
    (@binaries $array:ty, $values:expr) => {
        super::binaries($values)
    };
}

array_cells! {
    &'a str => StringArray, DataType::Utf8, collect;
    &'a [u8] => BinaryArray, DataType::Binary, binaries;
    bool => BooleanArray, DataType::Boolean, collect;
    u8 => PrimitiveArray<UInt8Type>, DataType::UInt8, collect;
    u32 => PrimitiveArray<UInt32Type>, DataType::UInt32, collect;
    u64 => PrimitiveArray<UInt64Type>, DataType::UInt64, collect;
    f32 => PrimitiveArray<Float32Type>, DataType::Float32, collect;
    f64 => PrimitiveArray<Float64Type>, DataType::Float64, collect;
}

/// Lists of numbers, one impl each (`&[u8]` is binary).
macro_rules! list_cells {
    ($($native:ty => $arrow:ty, $data_type:expr;)*) => {$(
        impl<'a> Cell<'a> for &'a [$native] {
            type Column = (&'a ListArray, &'a [$native]);

            fn data_type() -> DataType {
                super::list_of($data_type)
            }
            fn column(array: &'a ArrayRef) -> Option<Self::Column> {
                let list: &ListArray = array.as_any().downcast_ref()?;
                let items: &PrimitiveArray<$arrow> = list.values().as_any().downcast_ref()?;
                Some((list, items.values()))
            }
            fn is_valid(column: Self::Column, i: usize) -> bool {
                column.0.is_valid(i)
            }
            fn get(column: Self::Column, i: usize) -> Self {
                let offsets = column.0.value_offsets();
                &column.1[offsets[i] as usize..offsets[i + 1] as usize]
            }
            fn build<'r>(values: impl Iterator<Item = Option<&'r Self>> + Clone) -> Result<ArrayRef, TableError>
            where
                Self: 'r,
            {
                list::<$arrow>(values.map(|v| v.copied()))
            }
        }
    )*};
}

list_cells! {
    u32 => UInt32Type, DataType::UInt32;
    f32 => Float32Type, DataType::Float32;
    f64 => Float64Type, DataType::Float64;
}

/// A list column of these rows' values (`None`: a null row), its items in one buffer.
fn list<'r, T: ArrowPrimitiveType>(
    rows: impl Iterator<Item = Option<&'r [T::Native]>> + Clone,
) -> Result<ArrayRef, TableError> {
    let items: Vec<T::Native> = rows.clone().flatten().flat_map(|v| v.iter().copied()).collect();
    if items.len() > i32::MAX as usize {
        return Err(TableError::Build(format!(
            "a list column of this shard would hold {} items, over the {} an Arrow list column can: run with more shards (`shards=N`)",
            items.len(),
            i32::MAX
        )));
    }
    let offsets = OffsetBuffer::from_lengths(rows.clone().map(|v| v.map_or(0, <[T::Native]>::len)));
    let validity: Vec<bool> = rows.map(|v| v.is_some()).collect();
    let nulls = validity.contains(&false).then(|| NullBuffer::from(validity));
    let item_field = Arc::new(Field::new("item", T::DATA_TYPE, true));
    let values = Arc::new(PrimitiveArray::<T>::new(ScalarBuffer::from(items), None));
    ListArray::try_new(item_field, offsets, values, nulls)
        .map(|list| Arc::new(list) as ArrayRef)
        .map_err(|e| TableError::Build(e.to_string()))
}

#[cfg(test)]
mod tests {
    use rhpipe_engine::arrow::datatypes::DataType;

    crate::table_row! {
        /// Every kind of cell.
        #[derive(Debug, PartialEq, Clone, Copy)]
        struct Every<'a> {
            name: &'a str,
            note: Option<&'a str>,
            bytes: &'a [u8],
            maybe_bytes: Option<&'a [u8]>,
            flag: bool,
            maybe_flag: Option<bool>,
            small: u8,
            count: u32,
            total: u64,
            single: f32,
            double: Option<f64>,
            singles: &'a [f32],
            doubles: Option<&'a [f64]>,
            indices: &'a [u32],
        }
    }

    crate::table_row! {
        #[derive(Debug, PartialEq)]
        struct Part<'a> projects Every<'a> {
            name: &'a str,
            doubles: Option<&'a [f64]>,
        }
    }

    fn rows() -> Vec<Every<'static>> {
        let a = Every {
            name: "a",
            note: Some("n"),
            bytes: b"xy",
            maybe_bytes: None,
            flag: true,
            maybe_flag: Some(false),
            small: 7,
            count: 3,
            total: 1 << 40,
            single: 0.5,
            double: None,
            singles: &[1.0, 2.0],
            doubles: Some(&[3.0]),
            indices: &[],
        };
        let b = Every {
            name: "b",
            note: None,
            maybe_bytes: Some(b""),
            maybe_flag: None,
            double: Some(-1.25),
            singles: &[],
            doubles: None,
            indices: &[4, 5, 6],
            ..a
        };
        vec![a, b]
    }

    /// What is written is read back, nulls included, and a projection reads its columns only.
    #[test]
    fn rows_round_trip_through_a_batch() {
        let rows = rows();
        let batch = Every::write(&rows).unwrap();
        assert_eq!(batch.schema(), Every::schema());
        let batches = [batch];
        assert_eq!(Every::read(&batches).unwrap(), rows);
        let parts = Part::read(&batches).unwrap();
        assert_eq!(parts, rows.iter().map(Part::from).collect::<Vec<_>>());
        assert_eq!(parts[0].doubles, Some(&[3.0][..]));
    }

    /// The schema: names, types and nullability from the fields, lists as pyarrow writes them.
    #[test]
    fn the_schema_follows_the_fields() {
        let schema = Every::schema();
        let field = |name: &str| schema.field_with_name(name).unwrap().clone();
        assert_eq!(Every::COLUMNS.len(), 14);
        assert_eq!(schema.fields().len(), 14);
        assert_eq!((field("name").data_type().clone(), field("name").is_nullable()), (DataType::Utf8, false));
        assert_eq!((field("note").data_type().clone(), field("note").is_nullable()), (DataType::Utf8, true));
        assert_eq!(field("bytes").data_type(), &DataType::Binary);
        assert_eq!(field("total").data_type(), &DataType::UInt64);
        assert_eq!(field("doubles").data_type(), &crate::table::list_of(DataType::Float64));
        assert!(field("doubles").is_nullable() && !field("singles").is_nullable());
    }

    /// A missing or mistyped column is an error naming it.
    #[test]
    fn a_missing_column_is_named() {
        let batch = Part::write(&[Part { name: "a", doubles: None }]).unwrap();
        let err = Every::read(std::slice::from_ref(&batch)).unwrap_err();
        assert_eq!(err.to_string(), "upstream table lacks column `note` of the expected type");
    }
}
