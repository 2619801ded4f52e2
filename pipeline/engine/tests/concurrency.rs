//! Several processes (here: engines on threads, each with its own lock files' descriptors,
//! which `flock` treats like separate processes) running the same DAG on one empty cache:
//! every run succeeds, each shard is computed once and never by two at the same time, and
//! the outputs equal a single run's. Its own test binary, because it counts calls in statics.

use rhpipe_engine::arrow::array::{ArrayRef, StringArray, UInt64Array};
use rhpipe_engine::arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// A registry for the toy stages, with a toy vocabulary (the engine knows no dataset's).
fn toy_registry() -> Registry {
    let mut registry = Registry::new();
    registry.with_vocabulary(Vocabulary { expressions: vec!["a".into(), "b".into(), "c".into()], neutral: "a".into() });
    registry
}

fn schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("identity", DataType::Utf8, false),
        Field::new("value", DataType::UInt64, false),
    ]))
}

/// (stage, shard index) -> times computed; and how many computations are in flight now.
static COMPUTED: Mutex<BTreeMap<(&'static str, u32), usize>> = Mutex::new(BTreeMap::new());
static IN_FLIGHT: [AtomicUsize; 8] = [const { AtomicUsize::new(0) }; 8];
static OVERLAPS: AtomicUsize = AtomicUsize::new(0);

fn compute(stage: &'static str, shard: ShardSpec, items: &[Item]) -> ShardOutput {
    let slot = if stage == "source" { shard.index as usize } else { 4 + shard.index as usize };
    if IN_FLIGHT[slot].fetch_add(1, Ordering::SeqCst) > 0 {
        OVERLAPS.fetch_add(1, Ordering::SeqCst);
    }
    *COMPUTED.lock().unwrap().entry((stage, shard.index)).or_insert(0) += 1;
    std::thread::sleep(std::time::Duration::from_millis(15));
    IN_FLIGHT[slot].fetch_sub(1, Ordering::SeqCst);
    let ids: ArrayRef = Arc::new(items.iter().map(|i| Some(i.identity.as_str())).collect::<StringArray>());
    let values: ArrayRef = Arc::new(
        items.iter().map(|i| i.identity.len() as u64 * if stage == "source" { 1 } else { 2 }).collect::<UInt64Array>(),
    );
    ShardOutput { table: RecordBatch::try_new(schema(), vec![ids, values]).unwrap(), rejections: Vec::new() }
}

#[derive(Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
struct NoConfig {}

struct Source;
impl Stage for Source {
    type Config = NoConfig;
    const NAME: &'static str = "source";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &[];
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn discover(&self, _ctx: &RunContext, _config: &NoConfig) -> Result<Option<Discovery>, StageError> {
        Ok(Some(Discovery {
            items: (0..24).map(|n| Item { identity: format!("id{n:03}"), expressions: Vec::new() }).collect(),
            rejections: Vec::new(),
        }))
    }
    fn run_shard(&self, ctx: &ShardContext, _config: &NoConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        Ok(compute("source", ctx.shard, items))
    }
}

struct Sink;
impl Stage for Sink {
    type Config = NoConfig;
    const NAME: &'static str = "sink";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &["source"];
    fn output_schema(&self) -> SchemaRef {
        schema()
    }
    fn run_shard(&self, ctx: &ShardContext, _config: &NoConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        Ok(compute("sink", ctx.shard, items))
    }
}

fn engine(cache: &std::path::Path) -> Engine {
    let mut registry = toy_registry();
    registry.register(Source).register(Sink);
    let mut tree = ConfigTree::new(registry.default_config());
    let base: serde_yaml::Value =
        serde_yaml::from_str(&format!("{{cache: '{}', shards: 4, threads: 2}}", cache.display())).unwrap();
    tree.merge(&base, "test").unwrap();
    Engine::new(registry, tree, Vec::new()).unwrap()
}

fn outputs(cache: &std::path::Path) -> Vec<Vec<u8>> {
    let e = engine(cache);
    ["source", "sink"]
        .iter()
        .flat_map(|s| e.output_parts(s, false).unwrap())
        .map(|p| std::fs::read(p).unwrap())
        .collect()
}

#[test]
fn concurrent_runs_on_one_empty_cache_compute_each_shard_once() {
    let reference = tempfile::tempdir().unwrap();
    engine(reference.path()).run(&RunOptions::default()).unwrap();
    let expected = outputs(reference.path());
    for runs in [2, 3] {
        for trial in 0..20 {
            COMPUTED.lock().unwrap().clear();
            let dir = tempfile::tempdir().unwrap();
            let results: Vec<Result<Vec<StageReport>, EngineError>> = std::thread::scope(|scope| {
                let handles: Vec<_> =
                    (0..runs).map(|_| scope.spawn(|| engine(dir.path()).run(&RunOptions::default()))).collect();
                handles.into_iter().map(|h| h.join().unwrap()).collect()
            });
            for r in &results {
                assert!(r.is_ok(), "{runs} runs, trial {trial}: {:?}", r.as_ref().err().map(ToString::to_string));
            }
            let computed = COMPUTED.lock().unwrap().clone();
            assert_eq!(computed.len(), 8, "{computed:?}");
            assert!(
                computed.values().all(|n| *n == 1),
                "{runs} runs, trial {trial}: a shard computed twice: {computed:?}"
            );
            assert_eq!(outputs(dir.path()), expected);
            let leftovers: Vec<String> = walk(dir.path()).into_iter().filter(|n| n.starts_with(".tmp-")).collect();
            assert!(leftovers.is_empty(), "{leftovers:?}");
        }
    }
    assert_eq!(OVERLAPS.load(Ordering::SeqCst), 0, "two computations of one shard overlapped");
}

fn walk(dir: &std::path::Path) -> Vec<String> {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        if entry.path().is_dir() {
            names.extend(walk(&entry.path()));
        } else {
            names.push(entry.file_name().to_string_lossy().into_owned());
        }
    }
    names
}
