//! Stage `catalog` (global): one row per ingested identity — what a dataset card or an
//! annotator's filtering manifest starts from — read from every `ingest` shard at once.
//!
//! | column      | type         | meaning                                               |
//! |-------------|--------------|-------------------------------------------------------|
//! | identity    | utf8         | identity                                              |
//! | expressions | uint32       | accepted expression images                            |
//! | bytes       | uint64       | total image bytes                                     |
//! | width       | uint32, null | common width of the images; null if they differ or were not decoded |
//! | height      | uint32, null | common height, likewise                               |
//! | formats     | utf8         | image formats, sorted, comma-separated                |
//! | sources     | uint32       | distinct source files (tars or image files)           |

use crate::table;
use rhpipe_engine::arrow::array::{ArrayRef, StringArray, UInt32Array, UInt64Array};
use rhpipe_engine::arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rhpipe_engine::{Item, ShardContext, ShardOutput, Stage, StageError, StageKind};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

/// `catalog:` has no keys yet.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CatalogConfig {}

pub struct Catalog;

pub fn output_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("identity", DataType::Utf8, false),
        Field::new("expressions", DataType::UInt32, false),
        Field::new("bytes", DataType::UInt64, false),
        Field::new("width", DataType::UInt32, true),
        Field::new("height", DataType::UInt32, true),
        Field::new("formats", DataType::Utf8, false),
        Field::new("sources", DataType::UInt32, false),
    ]))
}

#[derive(Default)]
struct Summary {
    expressions: u32,
    bytes: u64,
    widths: BTreeSet<Option<u32>>,
    heights: BTreeSet<Option<u32>>,
    formats: BTreeSet<String>,
    sources: BTreeSet<String>,
}

impl Stage for Catalog {
    type Config = CatalogConfig;
    const NAME: &'static str = "catalog";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["ingest"];
    const KIND: StageKind = StageKind::Global;

    fn output_schema(&self) -> SchemaRef {
        output_schema()
    }

    fn run_shard(
        &self,
        ctx: &ShardContext,
        _config: &CatalogConfig,
        items: &[Item],
    ) -> Result<ShardOutput, StageError> {
        let mut summaries: BTreeMap<String, Summary> =
            items.iter().map(|i| (i.identity.clone(), Summary::default())).collect();
        for image in crate::ingest::read(ctx.upstream("ingest")?)? {
            let summary = summaries.entry(image.identity.to_string()).or_default();
            summary.expressions += 1;
            summary.bytes += image.length;
            summary.widths.insert(image.width);
            summary.heights.insert(image.height);
            summary.formats.insert(image.format.to_string());
            summary.sources.insert(image.source.to_string());
        }
        ctx.tick(summaries.len() as u64);
        let common =
            |set: &BTreeSet<Option<u32>>| if set.len() == 1 { set.iter().next().copied().flatten() } else { None };
        let rows: Vec<(&String, &Summary)> = summaries.iter().collect();
        let columns: Vec<ArrayRef> = vec![
            Arc::new(rows.iter().map(|(id, _)| Some(id.as_str())).collect::<StringArray>()),
            Arc::new(rows.iter().map(|(_, s)| s.expressions).collect::<UInt32Array>()),
            Arc::new(rows.iter().map(|(_, s)| s.bytes).collect::<UInt64Array>()),
            Arc::new(rows.iter().map(|(_, s)| common(&s.widths)).collect::<UInt32Array>()),
            Arc::new(rows.iter().map(|(_, s)| common(&s.heights)).collect::<UInt32Array>()),
            Arc::new(
                rows.iter()
                    .map(|(_, s)| Some(s.formats.iter().cloned().collect::<Vec<_>>().join(",")))
                    .collect::<StringArray>(),
            ),
            Arc::new(rows.iter().map(|(_, s)| s.sources.len() as u32).collect::<UInt32Array>()),
        ];
        Ok(ShardOutput { table: table::batch(output_schema(), columns)?, rejections: Vec::new() })
    }
}
