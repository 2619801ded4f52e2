//! The on-disk cache.
//!
//! ```text
//! <cache_root>/
//!   fingerprints-v1.json                 memo of input-file hashes
//!   <stage>-v<FORMAT_VERSION>/
//!     LATEST                             key of the last completed run (for stale causes)
//!     <key>/
//!       key.json                         everything the key was computed from
//!       config.yaml, overrides.yaml      the resolved config and the overrides of the run
//!       part-<i>-of-<n>.parquet          output rows of shard i
//!       rejections/part-<i>-of-<n>.parquet
//!       part-<i>-of-<n>.done.json        completion record: written last, so its presence
//!                                        is what makes a shard complete
//! ```
//! Every file is written to a temporary file in the same directory and renamed into
//! place, so a killed run leaves either the old state or a `.tmp-*` file, never a torn
//! file. A shard whose completion record is missing is redone; one that has it is never
//! rewritten (unless `force=true`).

use crate::error::EngineError;
use crate::shard::ShardSpec;
use arrow::datatypes::SchemaRef;
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Version of this layout and of the completion records; in every stage directory's name.
pub const FORMAT_VERSION: u32 = 1;

/// What a cache key was computed from, kept beside the outputs so that a later run can say
/// *why* its key differs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyInfo {
    pub stage: String,
    pub code_version: u32,
    /// The declared params: the stage's typed section (defaults filled in) and its global keys.
    pub params: serde_json::Value,
    pub upstream: BTreeMap<String, String>,
    /// Input file (as declared) -> SHA-256.
    pub inputs: BTreeMap<String, String>,
    pub key_algorithm: u32,
}

/// Written when a shard is complete.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CompletionRecord {
    pub format: u32,
    pub stage: String,
    pub key: String,
    pub shard: String,
    pub config: serde_json::Value,
    pub upstream: BTreeMap<String, String>,
    /// The input fingerprints (the full list is in `key.json`): count and combined digest.
    pub input_files: usize,
    pub inputs_digest: String,
    pub rows: usize,
    pub rejected: usize,
    pub rejected_by_code: BTreeMap<String, usize>,
    pub wall_time_s: f64,
    pub rhpipe_version: String,
}

#[derive(Debug, Clone)]
pub struct CacheStore {
    root: PathBuf,
}

impl CacheStore {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        CacheStore { root: root.into() }
    }
    pub fn root(&self) -> &Path {
        &self.root
    }
    pub fn stage_dir(&self, stage: &str) -> PathBuf {
        self.root.join(format!("{stage}-v{FORMAT_VERSION}"))
    }
    pub fn key_dir(&self, stage: &str, key: &str) -> PathBuf {
        self.stage_dir(stage).join(key)
    }
    pub fn part_path(&self, stage: &str, key: &str, shard: ShardSpec) -> PathBuf {
        self.key_dir(stage, key).join(format!("{}.parquet", shard.file_stem()))
    }
    pub fn rejections_path(&self, stage: &str, key: &str, shard: ShardSpec) -> PathBuf {
        self.key_dir(stage, key).join("rejections").join(format!("{}.parquet", shard.file_stem()))
    }
    pub fn record_path(&self, stage: &str, key: &str, shard: ShardSpec) -> PathBuf {
        self.key_dir(stage, key).join(format!("{}.done.json", shard.file_stem()))
    }

    pub fn read_record(&self, stage: &str, key: &str, shard: ShardSpec) -> Option<CompletionRecord> {
        let bytes = std::fs::read(self.record_path(stage, key, shard)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    /// A shard is complete when its record and both tables exist.
    pub fn is_complete(&self, stage: &str, key: &str, shard: ShardSpec) -> bool {
        self.record_path(stage, key, shard).is_file()
            && self.part_path(stage, key, shard).is_file()
            && self.rejections_path(stage, key, shard).is_file()
    }

    /// The shard counts for which this key has records, each with its complete shards.
    pub fn completed_layouts(&self, stage: &str, key: &str) -> BTreeMap<u32, Vec<ShardSpec>> {
        let mut layouts: BTreeMap<u32, Vec<ShardSpec>> = BTreeMap::new();
        let Ok(entries) = std::fs::read_dir(self.key_dir(stage, key)) else { return layouts };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let Some(spec) = name.strip_suffix(".done.json").and_then(parse_file_stem) else { continue };
            if self.is_complete(stage, key, spec) {
                layouts.entry(spec.count).or_default().push(spec);
            }
        }
        layouts.values_mut().for_each(|shards| shards.sort());
        layouts
    }

    /// The shard count for which every shard is complete, preferring `wanted`.
    pub fn complete_count(&self, stage: &str, key: &str, wanted: u32) -> Option<u32> {
        let layouts = self.completed_layouts(stage, key);
        let full = |n: &u32, shards: &Vec<ShardSpec>| shards.len() == *n as usize;
        if layouts.get(&wanted).is_some_and(|s| full(&wanted, s)) {
            return Some(wanted);
        }
        layouts.iter().find(|(n, s)| full(n, s)).map(|(n, _)| *n)
    }

    /// Removes leftovers of an interrupted write of this shard (temp files, a table without
    /// its record) so it is redone from scratch.
    pub fn discard_incomplete(&self, stage: &str, key: &str, shard: ShardSpec) -> Result<(), EngineError> {
        let dir = self.key_dir(stage, key);
        let stem = shard.file_stem();
        for folder in [dir.clone(), dir.join("rejections")] {
            let Ok(entries) = std::fs::read_dir(&folder) else { continue };
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                if name.starts_with(".tmp-") && name.contains(&stem) {
                    std::fs::remove_file(entry.path()).map_err(|e| EngineError::io(entry.path(), e))?;
                }
            }
        }
        Ok(())
    }

    /// Publishes one shard: both tables first, the completion record last.
    pub fn write_shard(
        &self,
        stage: &str,
        key: &str,
        shard: ShardSpec,
        table: &RecordBatch,
        rejections: &RecordBatch,
        record: &CompletionRecord,
    ) -> Result<(), EngineError> {
        write_parquet_atomic(&self.part_path(stage, key, shard), table)?;
        write_parquet_atomic(&self.rejections_path(stage, key, shard), rejections)?;
        let json = serde_json::to_vec_pretty(record).unwrap_or_default();
        write_atomic(&self.record_path(stage, key, shard), &json)
    }

    pub fn read_key_info(&self, stage: &str, key: &str) -> Option<KeyInfo> {
        let bytes = std::fs::read(self.key_dir(stage, key).join("key.json")).ok()?;
        serde_json::from_slice(&bytes).ok()
    }
    pub fn write_key_info(&self, key: &str, info: &KeyInfo) -> Result<(), EngineError> {
        let json = serde_json::to_vec_pretty(info).unwrap_or_default();
        write_atomic(&self.key_dir(&info.stage, key).join("key.json"), &json)
    }
    pub fn latest(&self, stage: &str) -> Option<String> {
        let text = std::fs::read_to_string(self.stage_dir(stage).join("LATEST")).ok()?;
        Some(text.trim().to_string()).filter(|k| !k.is_empty())
    }
    pub fn set_latest(&self, stage: &str, key: &str) -> Result<(), EngineError> {
        write_atomic(&self.stage_dir(stage).join("LATEST"), format!("{key}\n").as_bytes())
    }

    /// Reads the complete shards of a key (for a shard count), optionally only some shards.
    pub fn read_parts(&self, stage: &str, key: &str, shards: &[ShardSpec], rejections: bool) -> Result<Vec<RecordBatch>, EngineError> {
        let mut batches = Vec::new();
        for shard in shards {
            let path = if rejections { self.rejections_path(stage, key, *shard) } else { self.part_path(stage, key, *shard) };
            batches.extend(read_parquet(&path)?);
        }
        Ok(batches)
    }
}

fn parse_file_stem(stem: &str) -> Option<ShardSpec> {
    let rest = stem.strip_prefix("part-")?;
    let (i, n) = rest.split_once("-of-")?;
    let spec = ShardSpec { index: i.parse().ok()?, count: n.parse().ok()? };
    (spec.index < spec.count).then_some(spec)
}

/// Writes bytes to `path` through a temp file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EngineError> {
    let (tmp, mut file) = temp_beside(path)?;
    file.write_all(bytes).and_then(|_| file.sync_all()).map_err(|e| EngineError::io(&tmp, e))?;
    drop(file);
    std::fs::rename(&tmp, path).map_err(|e| EngineError::io(path, e))
}

fn temp_beside(path: &Path) -> Result<(PathBuf, std::fs::File), EngineError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| EngineError::io(dir, e))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    // Unique per process *and* call: cluster tasks on different nodes may share a pid and
    // write the same metadata file (key.json, the fingerprint memo) at the same moment.
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let nonce = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    let tmp = dir.join(format!(".tmp-{name}.{}.{nanos}.{nonce}", std::process::id()));
    let file = std::fs::File::create(&tmp).map_err(|e| EngineError::io(&tmp, e))?;
    Ok((tmp, file))
}

fn writer_properties() -> WriterProperties {
    // Fixed properties (and parquet-rs's fixed `created_by`) keep files bit-identical for
    // identical tables. Snappy: readable by every Parquet reader, cheap to decode.
    WriterProperties::builder().set_compression(Compression::SNAPPY).set_max_row_group_row_count(Some(64 * 1024)).build()
}

pub fn write_parquet_atomic(path: &Path, table: &RecordBatch) -> Result<(), EngineError> {
    let parquet_error = |e: parquet::errors::ParquetError| EngineError::Parquet { path: path.to_path_buf(), message: e.to_string() };
    let (tmp, file) = temp_beside(path)?;
    let mut writer = ArrowWriter::try_new(file, table.schema(), Some(writer_properties())).map_err(parquet_error)?;
    writer.write(table).map_err(parquet_error)?;
    let file = writer.into_inner().map_err(parquet_error)?;
    file.sync_all().map_err(|e| EngineError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| EngineError::io(path, e))
}

pub fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, EngineError> {
    let parquet_error = |message: String| EngineError::Parquet { path: path.to_path_buf(), message };
    let file = std::fs::File::open(path).map_err(|e| EngineError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| parquet_error(e.to_string()))?;
    reader.map(|batch| batch.map_err(|e| parquet_error(e.to_string()))).collect()
}

/// Checks a produced table against the declared schema (names, types, nullability).
pub fn check_schema(declared: &SchemaRef, table: &RecordBatch) -> Result<(), String> {
    let got = table.schema();
    if got.fields().len() != declared.fields().len() {
        return Err(format!("{} columns, declared {}", got.fields().len(), declared.fields().len()));
    }
    for (g, d) in got.fields().iter().zip(declared.fields()) {
        if g.name() != d.name() || g.data_type() != d.data_type() || (g.is_nullable() && !d.is_nullable()) {
            return Err(format!("column `{}` {:?} does not match declared `{}` {:?}", g.name(), g.data_type(), d.name(), d.data_type()));
        }
    }
    Ok(())
}
