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

use crate::ingest::Ingest;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::{Item, ShardContext, ShardOutput, Stage, StageError, StageKind};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// `catalog:` has no keys yet.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CatalogConfig {}

pub struct Catalog;

crate::table_row! {
    /// A row of `catalog`'s table (the module's schema): one identity.
    pub struct CatalogRow<'a> {
        pub identity: &'a str,
        pub expressions: u32,
        pub bytes: u64,
        /// The images' common width and height (null when they differ or were not decoded).
        pub width: Option<u32>,
        pub height: Option<u32>,
        /// The image formats, comma-separated.
        pub formats: &'a str,
        /// How many tars or folders the images came from.
        pub sources: u32,
    }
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
    const UPSTREAM: &'static [&'static str] = &[Ingest::NAME];
    const KIND: StageKind = StageKind::Global;

    fn output_schema(&self) -> SchemaRef {
        CatalogRow::schema()
    }

    fn run_shard(
        &self,
        ctx: &ShardContext,
        _config: &CatalogConfig,
        items: &[Item],
    ) -> Result<ShardOutput, StageError> {
        let mut summaries: BTreeMap<String, Summary> =
            items.iter().map(|i| (i.identity.clone(), Summary::default())).collect();
        for image in crate::ingest::IngestedImage::read(ctx.upstream(Ingest::NAME)?)? {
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
        let formats: Vec<String> =
            summaries.values().map(|s| s.formats.iter().cloned().collect::<Vec<_>>().join(",")).collect();
        let rows: Vec<CatalogRow> = summaries
            .iter()
            .zip(&formats)
            .map(|((identity, s), formats)| CatalogRow {
                identity,
                expressions: s.expressions,
                bytes: s.bytes,
                width: common(&s.widths),
                height: common(&s.heights),
                formats,
                sources: s.sources.len() as u32,
            })
            .collect();
        Ok(ShardOutput { table: CatalogRow::write(&rows)?, rejections: Vec::new() })
    }
}
