//! The toy three-stage DAG (source -> double -> total) the engine's tests run on.
#![allow(dead_code)]

use rhpipe_engine::arrow::array::{Array, ArrayRef, StringArray, UInt64Array};
use rhpipe_engine::arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

pub fn schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("identity", DataType::Utf8, false),
        Field::new("expression", DataType::Utf8, false),
        Field::new("value", DataType::UInt64, false),
    ]))
}

/// A registry for the toy stages, with a toy vocabulary (the engine knows no dataset's).
pub fn toy_registry() -> Registry {
    let mut registry = Registry::new();
    registry.with_vocabulary(Vocabulary { expressions: vec!["a".into(), "b".into(), "c".into()], neutral: "a".into() });
    registry
}

pub fn table(rows: &[(String, String, u64)]) -> RecordBatch {
    let ids: ArrayRef = Arc::new(rows.iter().map(|r| Some(r.0.as_str())).collect::<StringArray>());
    let exprs: ArrayRef = Arc::new(rows.iter().map(|r| Some(r.1.as_str())).collect::<StringArray>());
    let values: ArrayRef = Arc::new(rows.iter().map(|r| r.2).collect::<UInt64Array>());
    RecordBatch::try_new(schema(), vec![ids, exprs, values]).unwrap()
}

pub fn rows_of(batches: &[RecordBatch]) -> Vec<(String, String, u64)> {
    let mut rows = Vec::new();
    for b in batches {
        let ids = b.column(0).as_any().downcast_ref::<StringArray>().unwrap();
        let exprs = b.column(1).as_any().downcast_ref::<StringArray>().unwrap();
        let values = b.column(2).as_any().downcast_ref::<UInt64Array>().unwrap();
        rows.extend((0..b.num_rows()).map(|i| (ids.value(i).to_string(), exprs.value(i).to_string(), values.value(i))));
    }
    rows
}

#[derive(Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    pub identities: u32,
    /// Identities to reject at discovery.
    pub reject: Vec<String>,
    pub salt: u64,
}

pub struct Source;
impl Stage for Source {
    type Config = SourceConfig;
    const NAME: &'static str = "source";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &[];
    const GLOBAL_PARAMS: &'static [&'static str] = &["vocabulary"];
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn discover(&self, ctx: &RunContext, config: &SourceConfig) -> Result<Option<Discovery>, StageError> {
        let mut found = Discovery::default();
        for n in 0..config.identities {
            let identity = format!("id{n:03}");
            if config.reject.contains(&identity) {
                found.rejections.push(Rejection::identity(
                    &identity,
                    "planted",
                    format!("{identity} rejected on purpose"),
                ));
            } else {
                found.items.push(Item { identity, expressions: ctx.vocabulary.expressions.clone() });
            }
        }
        Ok(Some(found))
    }
    fn run_shard(&self, ctx: &ShardContext, config: &SourceConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let mut rows = Vec::new();
        for item in items {
            for (k, e) in item.expressions.iter().enumerate() {
                let n: u64 = item.identity[2..].parse().unwrap_or(0);
                rows.push((item.identity.clone(), e.clone(), n * 10 + k as u64 + config.salt));
            }
            ctx.tick(1);
        }
        Ok(ShardOutput { table: table(&rows), rejections: Vec::new() })
    }
}

#[derive(Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct DoubleConfig {
    /// `identity/expression` to reject.
    pub reject: Vec<String>,
}

pub struct Double;
impl Stage for Double {
    type Config = DoubleConfig;
    const NAME: &'static str = "double";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["source"];
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn run_shard(&self, ctx: &ShardContext, config: &DoubleConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let upstream = rows_of(ctx.upstream("source")?);
        let identities: Vec<&str> = items.iter().map(|i| i.identity.as_str()).collect();
        let mut rows = Vec::new();
        let mut rejections = Vec::new();
        for (identity, expression, value) in upstream {
            assert!(identities.contains(&identity.as_str()), "upstream rows are this shard's items");
            assert!(ctx.shard.contains(&identity));
            if config.reject.contains(&format!("{identity}/{expression}")) {
                rejections.push(Rejection::expression(&identity, &expression, "planted", "on purpose"));
            }
            rows.push((identity, expression, value * 2));
        }
        Ok(ShardOutput { table: table(&rows), rejections })
    }
}

pub struct Total;
impl Stage for Total {
    type Config = DoubleConfig;
    const NAME: &'static str = "total";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["double"];
    const KIND: StageKind = StageKind::Global;
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn run_shard(&self, ctx: &ShardContext, _config: &DoubleConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let mut rows = rows_of(ctx.upstream("double")?);
        rows.sort();
        let sum: u64 = rows.iter().map(|r| r.2).sum();
        let count = rows.len() as u64;
        Ok(ShardOutput {
            table: table(&[
                ("all".into(), format!("{} identities", items.len()), sum),
                ("all".into(), "rows".into(), count),
            ]),
            rejections: Vec::new(),
        })
    }
}

pub fn engine(cache: &std::path::Path, overrides: &[&str]) -> Engine {
    let mut registry = toy_registry();
    registry.register(Source).register(Double).register(Total);
    let mut tree = ConfigTree::new(registry.default_config());
    let base: serde_yaml::Value = serde_yaml::from_str(&format!(
        "{{cache: '{}', shards: 3, vocabulary: {{expressions: [a, b, c], neutral: a}}, source: {{identities: 20, reject: [id004]}}, double: {{reject: [id007/b]}}}}",
        cache.display()
    ))
    .unwrap();
    tree.merge(&base, "test").unwrap();
    for text in overrides {
        tree.apply(&overrides::parse_override(text).unwrap()).unwrap();
    }
    Engine::new(registry, tree, overrides.iter().map(|s| s.to_string()).collect()).unwrap()
}

pub fn output(engine: &Engine, stage: &str) -> Vec<(String, String, u64)> {
    let parts = engine.output_parts(stage, false).unwrap();
    let mut rows: Vec<_> = parts.iter().flat_map(|p| rows_of(&store::read_parquet(p).unwrap())).collect();
    rows.sort();
    rows
}

pub fn freshness(engine: &Engine) -> Vec<(String, Freshness)> {
    engine.plan().unwrap().into_iter().map(|p| (p.name.to_string(), p.freshness)).collect()
}
