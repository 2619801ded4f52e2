//! The `rejections` table every stage writes beside its output.
//!
//! | column     | type         | meaning                                               |
//! |------------|--------------|-------------------------------------------------------|
//! | identity   | utf8         | the identity                                          |
//! | expression | utf8, null   | the expression at fault, if one is                    |
//! | scope      | utf8         | `identity` (all its rows dropped) or `expression`     |
//! | stage      | utf8         | the stage that rejected it                            |
//! | code       | utf8         | stable reason code (`checksum_mismatch`, ...)         |
//! | message    | utf8         | what went wrong, naming file, identity and expression |
//! | source     | utf8, null   | the file or `tar!member` at fault                     |

use crate::stage::{Rejection, EXPRESSION_COLUMN, IDENTITY_COLUMN};
use arrow::array::{Array, ArrayRef, BooleanArray, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

pub fn rejections_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(IDENTITY_COLUMN, DataType::Utf8, false),
        Field::new(EXPRESSION_COLUMN, DataType::Utf8, true),
        Field::new("scope", DataType::Utf8, false),
        Field::new("stage", DataType::Utf8, false),
        Field::new("code", DataType::Utf8, false),
        Field::new("message", DataType::Utf8, false),
        Field::new("source", DataType::Utf8, true),
    ]))
}

pub fn rejections_table(stage: &str, rejections: &[Rejection]) -> Result<RecordBatch, String> {
    fn column<'a>(rejections: &'a [Rejection], f: impl Fn(&'a Rejection) -> Option<&'a str>) -> ArrayRef {
        Arc::new(rejections.iter().map(f).collect::<StringArray>())
    }
    RecordBatch::try_new(
        rejections_schema(),
        vec![
            column(rejections, |r| Some(r.identity.as_str())),
            column(rejections, |r| r.expression.as_deref()),
            column(rejections, |r| Some(if r.whole_identity { "identity" } else { "expression" })),
            column(rejections, |_| Some(stage)),
            column(rejections, |r| Some(r.code.as_str())),
            column(rejections, |r| Some(r.message.as_str())),
            column(rejections, |r| r.source.as_deref()),
        ],
    )
    .map_err(|e| e.to_string())
}

pub fn summarize(rejections: &[Rejection]) -> BTreeMap<String, usize> {
    let mut counts = BTreeMap::new();
    for r in rejections {
        *counts.entry(r.code.clone()).or_insert(0) += 1;
    }
    counts
}

/// Removes the rows of `table` that a rejection covers (see [`Rejection::covers`]).
pub fn drop_rejected_rows(table: &RecordBatch, rejections: &[Rejection]) -> Result<RecordBatch, String> {
    if rejections.is_empty() {
        return Ok(table.clone());
    }
    let strings =
        |name: &str| table.column_by_name(name).and_then(|c| c.as_any().downcast_ref::<StringArray>().cloned());
    let Some(ids) = strings(IDENTITY_COLUMN) else {
        return Err(format!("output table has no utf8 `{IDENTITY_COLUMN}` column"));
    };
    let exprs = strings(EXPRESSION_COLUMN);
    let rejected_ids: BTreeSet<&str> = rejections.iter().map(|r| r.identity.as_str()).collect();
    let keep: BooleanArray = (0..table.num_rows())
        .map(|row| {
            let id = ids.value(row);
            if !rejected_ids.contains(id) {
                return Some(true);
            }
            let expression = exprs.as_ref().filter(|e| e.is_valid(row)).map(|e| e.value(row));
            Some(!rejections.iter().any(|r| r.covers(id, expression)))
        })
        .collect();
    arrow::compute::filter_record_batch(table, &keep).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_rejection_drops_all_rows_expression_rejection_one() {
        let schema = Arc::new(Schema::new(vec![
            Field::new(IDENTITY_COLUMN, DataType::Utf8, false),
            Field::new(EXPRESSION_COLUMN, DataType::Utf8, false),
        ]));
        let table = RecordBatch::try_new(
            schema,
            vec![
                Arc::new(StringArray::from(vec!["a", "a", "b", "b", "c"])),
                Arc::new(StringArray::from(vec!["x", "y", "x", "y", "x"])),
            ],
        )
        .unwrap();
        let rejections =
            vec![Rejection::identity("a", "bad", "a is bad"), Rejection::expression("b", "y", "bad", "b/y is bad")];
        let kept = drop_rejected_rows(&table, &rejections).unwrap();
        let ids = kept.column(0).as_any().downcast_ref::<StringArray>().unwrap();
        let exprs = kept.column(1).as_any().downcast_ref::<StringArray>().unwrap();
        let rows: Vec<(&str, &str)> = (0..kept.num_rows()).map(|i| (ids.value(i), exprs.value(i))).collect();
        assert_eq!(rows, vec![("b", "x"), ("c", "x")]);
        let table = rejections_table("ingest", &rejections).unwrap();
        assert_eq!(table.num_rows(), 2);
        assert_eq!(summarize(&rejections).get("bad"), Some(&2));
    }
}
