//! The engine's contracts with a stage, on the toy DAG: a missing input, corrupt or
//! truncated shards, undeclared upstreams and parameters, declared columns only, streamed
//! columns.

mod toy;

use rhpipe_engine::arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use toy::*;

#[derive(Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
struct ReaderConfig {
    file: String,
}

/// A stage whose declared input may be missing.
struct Reader;
impl Stage for Reader {
    type Config = ReaderConfig;
    const NAME: &'static str = "reader";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["source"];
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn input_files(&self, _ctx: &RunContext, config: &ReaderConfig) -> Result<Vec<std::path::PathBuf>, StageError> {
        Ok(vec![config.file.clone().into()])
    }
    fn run_shard(
        &self,
        _ctx: &ShardContext,
        config: &ReaderConfig,
        _items: &[Item],
    ) -> Result<ShardOutput, StageError> {
        std::fs::read(&config.file).map_err(|e| format!("{}: {e}", config.file))?;
        Ok(ShardOutput { table: table(&[]), rejections: Vec::new() })
    }
}

#[test]
fn a_missing_input_of_one_stage_does_not_stop_planning_or_other_stages() {
    let dir = tempfile::tempdir().unwrap();
    let mut registry = toy_registry();
    registry.register(Source).register(Reader);
    let mut tree = ConfigTree::new(registry.default_config());
    let file = dir.path().join("later.csv");
    let base: serde_yaml::Value = serde_yaml::from_str(&format!(
        "{{cache: '{}', source: {{identities: 3}}, reader: {{file: '{}'}}}}",
        dir.path().join("c").display(),
        file.display()
    ))
    .unwrap();
    tree.merge(&base, "test").unwrap();
    let e = Engine::new(registry, tree, Vec::new()).unwrap();
    let plans = e.plan().unwrap();
    assert_eq!(plans[1].info.inputs.values().next().map(String::as_str), Some(engine::MISSING_INPUT));
    e.run(&RunOptions { target: Some("source".into()), ..Default::default() }).unwrap();
    let err = e.run(&RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("later.csv"), "{err}");
    // Once the file exists, the key changes (input added) and the stage runs.
    std::fs::write(&file, "x").unwrap();
    let states = freshness(&e);
    assert!(states[0].1.is_fresh());
    e.run(&RunOptions::default()).unwrap();
}

/// Every output and rejections file of every stage, by path, as bytes.
fn cache_files(cache: &std::path::Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut files = std::collections::BTreeMap::new();
    let mut stack = vec![cache.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap().flatten() {
            let path = entry.path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "parquet") {
                files.insert(path.clone(), std::fs::read(&path).unwrap());
            }
        }
    }
    files
}

#[test]
fn a_flipped_byte_or_a_truncation_is_corrupt_and_the_next_run_recomputes_it() {
    let dir = tempfile::tempdir().unwrap();
    engine(dir.path(), &[]).run(&RunOptions::default()).unwrap();
    let intact = cache_files(dir.path());
    let double_part = engine(dir.path(), &[]).output_parts("double", false).unwrap()[1].clone();
    let total_part = engine(dir.path(), &[]).output_parts("total", false).unwrap()[0].clone();

    let mut bytes = std::fs::read(&double_part).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x40;
    std::fs::write(&double_part, &bytes).unwrap();
    // A new process (a new engine: its own verification memo) sees it before running.
    let e = engine(dir.path(), &[]);
    let states = freshness(&e);
    match &states[1] {
        (name, Freshness::Corrupt(problems)) => {
            assert_eq!(name, "double");
            assert!(
                problems.len() == 1
                    && problems[0].contains("shard 1/3")
                    && problems[0].contains("part-1-of-3.parquet")
                    && problems[0].contains("altered"),
                "{problems:?}"
            );
        }
        other => panic!("{other:?}"),
    }
    assert!(states[0].1.is_fresh() && states[2].1.is_fresh(), "{states:?}");
    assert!(e.read_output("double").is_err(), "a corrupt shard is never read");
    let reports = e.run(&RunOptions::default()).unwrap();
    assert!(
        matches!(reports[1].outcome, StageOutcome::Ran { shards_run: 1, shards_cached: 2 }),
        "{:?}",
        reports[1].outcome
    );
    assert_eq!(cache_files(dir.path()), intact, "recomputed bytes equal the originals");

    // Truncated: same, and the shard's own reader refuses it in the meantime.
    let len = std::fs::metadata(&total_part).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&total_part).unwrap().set_len(len / 2).unwrap();
    let e = engine(dir.path(), &[]);
    let status = freshness(&e)[2].1.to_string();
    assert!(status.starts_with("corrupt (") && status.contains("truncated"), "{status}");
    e.run(&RunOptions::default()).unwrap();
    assert_eq!(cache_files(dir.path()), intact);
    assert!(freshness(&engine(dir.path(), &[])).iter().all(|(_, f)| f.is_fresh()));

    // A lost table or an unreadable record is corrupt too.
    std::fs::remove_file(&double_part).unwrap();
    assert!(freshness(&engine(dir.path(), &[]))[1].1.to_string().contains("No such file"));
    engine(dir.path(), &[]).run(&RunOptions::default()).unwrap();
    let record = double_part.with_file_name("part-1-of-3.done.json");
    std::fs::write(&record, b"{ not json").unwrap();
    assert!(freshness(&engine(dir.path(), &[]))[1].1.to_string().contains("unreadable completion record"));
    engine(dir.path(), &[]).run(&RunOptions::default()).unwrap();
    assert_eq!(cache_files(dir.path()), intact);
}

/// Reads a stage it does not declare (a typo of `source`), or declares a global parameter
/// that is not a config key.
struct Careless<const READ_TYPO: bool>;
impl<const READ_TYPO: bool> Stage for Careless<READ_TYPO> {
    type Config = DoubleConfig;
    const NAME: &'static str = "careless";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["source"];
    const GLOBAL_PARAMS: &'static [&'static str] =
        if READ_TYPO { &["vocabulary.neutral"] } else { &["vocabulary.neutrl"] };
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn run_shard(
        &self,
        ctx: &ShardContext,
        _config: &DoubleConfig,
        _items: &[Item],
    ) -> Result<ShardOutput, StageError> {
        let rows = rows_of(ctx.upstream(if READ_TYPO { "sorce" } else { "source" })?);
        Ok(ShardOutput { table: table(&rows), rejections: Vec::new() })
    }
}

fn careless_engine<const READ_TYPO: bool>(cache: &std::path::Path) -> Result<Engine, EngineError> {
    let mut registry = toy_registry();
    registry.register(Source).register(Careless::<READ_TYPO>);
    let mut tree = ConfigTree::new(registry.default_config());
    let base: serde_yaml::Value =
        serde_yaml::from_str(&format!("{{cache: '{}', shards: 1, source: {{identities: 3}}}}", cache.display()))
            .unwrap();
    tree.merge(&base, "test").unwrap();
    Engine::new(registry, tree, Vec::new())
}

#[test]
fn reading_an_undeclared_upstream_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let error = careless_engine::<true>(dir.path()).unwrap().run(&RunOptions::default()).unwrap_err();
    let text = error.to_string();
    assert!(
        text.contains("stage `careless`, shard 0/1: ")
            && text.contains("reads upstream `sorce`, which the stage does not declare in UPSTREAM (declared: source)"),
        "{text}"
    );
    // The stage's error reaches the caller typed, not flattened to its message.
    match error {
        EngineError::StageFailed { stage, phase: StagePhase::Shard(shard), error } => {
            assert_eq!((stage.as_str(), shard.as_str()), ("careless", "0/1"));
            assert!(error.downcast_ref::<UndeclaredUpstream>().is_some(), "{error:?}");
        }
        other => panic!("expected StageFailed, got {other:?}"),
    }
}

#[test]
fn a_misspelt_global_parameter_fails_at_start_up() {
    let dir = tempfile::tempdir().unwrap();
    let err = careless_engine::<false>(dir.path()).err().expect("refused").to_string();
    assert!(
        err.contains("careless") && err.contains("`vocabulary.neutrl`") && err.contains("not a config key"),
        "{err}"
    );
}

/// Declares that it reads only `identity` and `expression` of `double` (not `value`).
struct Narrow;
impl Stage for Narrow {
    type Config = DoubleConfig;
    const NAME: &'static str = "narrow";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["double"];
    const UPSTREAM_COLUMNS: &'static [(&'static str, &'static [&'static str])] =
        &[("double", &["identity", "expression"])];
    const KIND: StageKind = StageKind::Global;
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn run_shard(&self, ctx: &ShardContext, _config: &DoubleConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let batches = ctx.upstream("double")?;
        let columns: Vec<String> = batches
            .iter()
            .flat_map(|b| b.schema().fields().iter().map(|f| f.name().clone()).collect::<Vec<_>>())
            .collect();
        let rows = batches.iter().map(|b| b.num_rows() as u64).sum();
        Ok(ShardOutput {
            table: table(&[(columns.join(","), format!("{} identities", items.len()), rows)]),
            rejections: Vec::new(),
        })
    }
}

#[test]
fn a_stage_gets_only_the_upstream_columns_it_declares() {
    let dir = tempfile::tempdir().unwrap();
    let mut registry = toy_registry();
    registry.register(Source).register(Double).register(Narrow);
    let mut tree = ConfigTree::new(registry.default_config());
    let base: serde_yaml::Value = serde_yaml::from_str(&format!(
        "{{cache: '{}', shards: 3, vocabulary: {{expressions: [a, b, c], neutral: a}}, source: {{identities: 5}}}}",
        dir.path().display()
    ))
    .unwrap();
    tree.merge(&base, "test").unwrap();
    let e = Engine::new(registry, tree, Vec::new()).unwrap();
    e.run(&RunOptions::default()).unwrap();
    let narrow = output(&e, "narrow");
    // Every shard's batches hold just the two columns; items still come from them.
    assert_eq!(narrow.len(), 1);
    let (columns, items, rows) = &narrow[0];
    assert!(
        columns.split(',').collect::<std::collections::BTreeSet<_>>()
            == ["expression", "identity"].into_iter().collect()
            && !columns.contains("value"),
        "{columns}"
    );
    assert_eq!((items.as_str(), *rows), ("5 identities", 15));
}

/// `source`'s rows with a binary `blob` (`identity/expression:value`, null for expression `b`).
struct Blob;
impl Stage for Blob {
    type Config = DoubleConfig;
    const NAME: &'static str = "blob";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["source"];
    fn output_schema(&self) -> SchemaRef {
        let mut fields = schema().fields().iter().map(|f| f.as_ref().clone()).collect::<Vec<_>>();
        fields.push(Field::new("blob", DataType::Binary, true));
        Arc::new(Schema::new(fields))
    }
    fn run_shard(
        &self,
        ctx: &ShardContext,
        _config: &DoubleConfig,
        _items: &[Item],
    ) -> Result<ShardOutput, StageError> {
        let rows = rows_of(ctx.upstream("source")?);
        let blobs: Vec<Option<String>> =
            rows.iter().map(|(i, e, v)| (e != "b").then(|| format!("{i}/{e}:{v}"))).collect();
        let base = table(&rows);
        let mut columns = base.columns().to_vec();
        columns.push(Arc::new(
            blobs.iter().map(|b| b.as_deref().map(str::as_bytes)).collect::<arrow::array::BinaryArray>(),
        ));
        Ok(ShardOutput { table: RecordBatch::try_new(self.output_schema(), columns).unwrap(), rejections: Vec::new() })
    }
}

/// Reads `blob`'s `blob` value by value; a row's value is 1 if it found the blob its
/// other columns name (0 for a null one), and `identity` holds the upstream's columns.
struct Streaming;
impl Stage for Streaming {
    type Config = DoubleConfig;
    const NAME: &'static str = "streaming";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["blob"];
    const UPSTREAM_STREAMED: &'static [(&'static str, &'static str)] = &[("blob", "blob")];
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn run_shard(
        &self,
        ctx: &ShardContext,
        _config: &DoubleConfig,
        _items: &[Item],
    ) -> Result<ShardOutput, StageError> {
        let (batches, blobs) = (ctx.upstream("blob")?, ctx.streamed("blob", "blob")?);
        assert!(ctx.streamed("blob", "value").is_err(), "only declared columns stream");
        let mut rows = Vec::new();
        for (b, batch) in batches.iter().enumerate() {
            let columns: Vec<String> = batch.schema().fields().iter().map(|f| f.name().clone()).collect();
            for (i, (identity, expression, value)) in rows_of(std::slice::from_ref(batch)).into_iter().enumerate() {
                let found = blobs.value(b, i)?.map(|bytes| String::from_utf8(bytes).unwrap());
                let expected = (expression != "b").then(|| format!("{identity}/{expression}:{value}"));
                assert_eq!(found, expected);
                rows.push((format!("{identity} {}", columns.join(",")), expression, u64::from(found.is_some())));
            }
        }
        let missing = blobs.value(batches.len(), 0).expect_err("a row that is not there is an error").to_string();
        assert_eq!(missing, format!("streamed column `blob` has no row 0 in upstream batch {}", batches.len()));
        Ok(ShardOutput { table: table(&rows), rejections: Vec::new() })
    }
}

#[test]
fn a_streamed_column_is_read_value_by_value_at_the_same_and_another_shard_count() {
    let dir = tempfile::tempdir().unwrap();
    let engine = |shards: u32| {
        let mut registry = toy_registry();
        registry.register(Source).register(Blob).register(Streaming);
        let mut tree = ConfigTree::new(registry.default_config());
        let base: serde_yaml::Value = serde_yaml::from_str(&format!("{{cache: '{}', shards: {shards}, vocabulary: {{expressions: [a, b, c], neutral: a}}, source: {{identities: 7}}}}", dir.path().display())).unwrap();
        tree.merge(&base, "test").unwrap();
        Engine::new(registry, tree, Vec::new()).unwrap()
    };
    // `blob` at 2 shards, then `streaming` at 2 (part i read directly) and at 3 (every part
    // read, rows filtered to the shard).
    engine(2).run(&RunOptions { target: Some("blob".into()), ..Default::default() }).unwrap();
    for shards in [2, 3] {
        let e = engine(shards);
        e.run(&RunOptions { target: Some("streaming".into()), only: true, force: true, ..Default::default() }).unwrap();
        let rows = output(&e, "streaming");
        assert_eq!(rows.len(), 21, "{shards} shards");
        assert!(
            rows.iter()
                .all(|(id, e, found)| id.ends_with(" identity,expression,value") && *found == u64::from(e != "b")),
            "{rows:?}"
        );
    }
}
