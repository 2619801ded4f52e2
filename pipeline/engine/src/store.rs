//! The on-disk cache (its naming: [`crate::layout`]).
//!
//! Every file is written to a temporary file in the same directory and renamed into
//! place, so a killed run leaves either the old state or a `.tmp-*` file, never a torn
//! file. A shard whose completion record is missing is redone; one that has it is never
//! rewritten (unless `force=true`) — as long as both tables still have the bytes the record
//! says ([`ShardState`]). A table that was truncated, altered or lost since is *corrupt*: no
//! reader uses it, `dag` / `status` show it, and the next run recomputes it. Each shard is
//! verified once per process, by hashing its tables or by the memo of an earlier process's
//! check when neither table has changed since ([`crate::verification`]).
//!
//! Concurrent runs on one cache: a process computes a shard only while it holds the shard's
//! `.lock` file (`flock`, exclusive). The OS releases it when the process exits, however it
//! dies, so a kill -9 never leaves a stuck lock; a second process waits for it, then finds
//! the shard complete and skips it. Holding the lock is also what makes it safe to delete the
//! shard's leftover temp files: no live process can be writing them. On NFS, Linux emulates
//! `flock` with POSIX byte-range locks (NFSv4, or v3 with `lockd`); Lustre needs the `flock`
//! mount option and BeeGFS `tuneUseGlobalFileLocks`. Where locks are unsupported (`ENOLCK`,
//! `EOPNOTSUPP`) rhpipe warns and runs unlocked.

use crate::error::EngineError;
use crate::shard::ShardSpec;
use crate::verification;
use arrow::datatypes::SchemaRef;
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

pub use crate::layout::{CacheLayout, FORMAT_VERSION};

/// Size and BLAKE3 hash of a published file. BLAKE3 rather than SHA-256 because every
/// shard is hashed again after it is written (by the next process that plans or reads it,
/// before its check is remembered): at SIMD speed (GB/s on one core) that costs little next
/// to reading the files at all.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileDigest {
    pub bytes: u64,
    pub blake3: String,
}

impl FileDigest {
    pub fn of(bytes: &[u8]) -> Self {
        FileDigest { bytes: bytes.len() as u64, blake3: blake3::hash(bytes).to_hex().to_string() }
    }
}

/// Where one shard of a key stands on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ShardState {
    /// No completion record: never computed, or interrupted before it was published.
    Absent,
    /// The record exists and both tables have exactly the bytes it records.
    Complete,
    /// A record exists but a table is missing, truncated or altered, or the record itself is
    /// unreadable: what is wrong, naming the file.
    Corrupt(String),
}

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
    /// The output table's file, as published (filled in by [`CacheStore::write_shard`]).
    pub table: FileDigest,
    /// The rejections table's file, as published.
    pub rejections_table: FileDigest,
}

#[derive(Debug, Clone)]
pub struct CacheStore {
    layout: CacheLayout,
    /// Completion records whose tables this process has verified (or written).
    verified: Arc<Mutex<BTreeSet<PathBuf>>>,
}

/// Held while a process computes a shard; dropping it (or the process dying) releases it.
#[derive(Debug)]
pub struct ShardLock {
    _file: Option<std::fs::File>,
}

impl CacheStore {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        CacheStore { layout: CacheLayout::new(root), verified: Arc::default() }
    }
    pub fn layout(&self) -> &CacheLayout {
        &self.layout
    }
    pub fn root(&self) -> &Path {
        self.layout.root()
    }

    pub fn read_record(&self, stage: &str, key: &str, shard: ShardSpec) -> Option<CompletionRecord> {
        let bytes = std::fs::read(self.layout.record(stage, key, shard)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    /// Whether the shard is published and intact (verified once per process, then memoized).
    pub fn shard_state(&self, stage: &str, key: &str, shard: ShardSpec) -> ShardState {
        let record_path = self.layout.record(stage, key, shard);
        if self.is_verified(&record_path) {
            return ShardState::Complete;
        }
        let bytes = match std::fs::read(&record_path) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return ShardState::Absent,
            Err(e) => return ShardState::Corrupt(format!("{}: {e}", record_path.display())),
        };
        let record: CompletionRecord = match serde_json::from_slice(&bytes) {
            Ok(record) => record,
            Err(e) => {
                return ShardState::Corrupt(format!("{}: unreadable completion record ({e})", record_path.display()))
            }
        };
        let tables = [
            (self.layout.part(stage, key, shard), &record.table),
            (self.layout.rejections_part(stage, key, shard), &record.rejections_table),
        ];
        let tables = tables.each_ref().map(|(path, digest)| (path.as_path(), *digest));
        if let Err(problem) =
            verification::check_tables(&self.layout.verified(stage, key, shard), tables, verification::SETTLE)
        {
            return ShardState::Corrupt(problem);
        }
        self.mark_verified(record_path);
        ShardState::Complete
    }

    fn is_verified(&self, record_path: &Path) -> bool {
        self.verified.lock().map(|set| set.contains(record_path)).unwrap_or(false)
    }
    fn mark_verified(&self, record_path: PathBuf) {
        if let Ok(mut set) = self.verified.lock() {
            set.insert(record_path);
        }
    }

    /// A shard is complete when its record exists and both tables match it.
    pub fn is_complete(&self, stage: &str, key: &str, shard: ShardSpec) -> bool {
        self.shard_state(stage, key, shard) == ShardState::Complete
    }

    /// The shards of `count` (of this key) that have a record but fail verification.
    pub fn corrupt_shards(&self, stage: &str, key: &str, count: u32) -> Vec<(ShardSpec, String)> {
        self.recorded_shards(stage, key)
            .into_iter()
            .filter(|s| s.count == count)
            .filter_map(|s| match self.shard_state(stage, key, s) {
                ShardState::Corrupt(problem) => Some((s, problem)),
                _ => None,
            })
            .collect()
    }

    /// Every shard of this key with a completion record, intact or not.
    fn recorded_shards(&self, stage: &str, key: &str) -> Vec<ShardSpec> {
        let Ok(entries) = std::fs::read_dir(self.layout.key_dir(stage, key)) else { return Vec::new() };
        let mut shards: Vec<ShardSpec> = entries
            .flatten()
            .filter_map(|entry| CacheLayout::record_shard(&entry.file_name().to_string_lossy()))
            .collect();
        shards.sort();
        shards
    }

    /// The shard counts for which this key has records, each with its complete shards.
    pub fn completed_layouts(&self, stage: &str, key: &str) -> BTreeMap<u32, Vec<ShardSpec>> {
        let mut layouts: BTreeMap<u32, Vec<ShardSpec>> = BTreeMap::new();
        for spec in self.recorded_shards(stage, key) {
            if self.is_complete(stage, key, spec) {
                layouts.entry(spec.count).or_default().push(spec);
            }
        }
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

    /// Takes the shard's lock, waiting while another live process holds it.
    pub fn lock_shard(&self, stage: &str, key: &str, shard: ShardSpec) -> Result<ShardLock, EngineError> {
        let path = self.layout.lock(stage, key, shard);
        let dir = self.layout.key_dir(stage, key);
        std::fs::create_dir_all(&dir).map_err(|e| EngineError::io(&dir, e))?;
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| EngineError::io(&path, e))?;
        let unsupported =
            |e: &std::io::Error| matches!(e.raw_os_error(), Some(code) if code == ENOLCK || code == EOPNOTSUPP);
        match file.try_lock() {
            Ok(()) => Ok(ShardLock { _file: Some(file) }),
            Err(std::fs::TryLockError::WouldBlock) => {
                tracing::info!(stage, shard = %shard, lock = %path.display(), "another rhpipe process is computing this shard: waiting for it");
                match file.lock() {
                    Ok(()) => Ok(ShardLock { _file: Some(file) }),
                    Err(e) if unsupported(&e) => Ok(unlocked(&path, &e)),
                    Err(e) => Err(EngineError::io(&path, e)),
                }
            }
            Err(std::fs::TryLockError::Error(e)) if unsupported(&e) => Ok(unlocked(&path, &e)),
            Err(std::fs::TryLockError::Error(e)) => Err(EngineError::io(&path, e)),
        }
    }

    /// Removes what an interrupted or corrupt earlier attempt left of this shard (temp files
    /// of dead processes, the record of a shard that fails verification) so it is redone
    /// from scratch. Call it only while holding the shard's lock: then no live process is
    /// writing these files.
    pub fn discard_incomplete(&self, stage: &str, key: &str, shard: ShardSpec) -> Result<(), EngineError> {
        for folder in [self.layout.key_dir(stage, key), self.layout.rejections_dir(stage, key)] {
            let Ok(entries) = std::fs::read_dir(&folder) else { continue };
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                if CacheLayout::is_temp_of(&name, shard) {
                    std::fs::remove_file(entry.path()).map_err(|e| EngineError::io(entry.path(), e))?;
                }
            }
        }
        if let ShardState::Corrupt(problem) = self.shard_state(stage, key, shard) {
            tracing::warn!(stage, shard = %shard, "recomputing a corrupt shard: {problem}");
            let record = self.layout.record(stage, key, shard);
            std::fs::remove_file(&record).map_err(|e| EngineError::io(&record, e))?;
            remove_if_present(&self.layout.verified(stage, key, shard))?;
        }
        Ok(())
    }

    /// Publishes one shard: both tables first, the completion record (with their digests) last.
    pub fn write_shard(
        &self,
        stage: &str,
        key: &str,
        shard: ShardSpec,
        table: &RecordBatch,
        rejections: &RecordBatch,
        mut record: CompletionRecord,
    ) -> Result<CompletionRecord, EngineError> {
        // A memo left by a deleted record would describe other files (a forced re-run).
        remove_if_present(&self.layout.verified(stage, key, shard))?;
        record.table = write_parquet_atomic(&self.layout.part(stage, key, shard), table)?;
        record.rejections_table = write_parquet_atomic(&self.layout.rejections_part(stage, key, shard), rejections)?;
        let json = serde_json::to_vec_pretty(&record).unwrap_or_default();
        let record_path = self.layout.record(stage, key, shard);
        write_atomic(&record_path, &json)?;
        self.mark_verified(record_path);
        Ok(record)
    }

    pub fn read_key_info(&self, stage: &str, key: &str) -> Option<KeyInfo> {
        let bytes = std::fs::read(self.layout.key_info(stage, key)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }
    pub fn write_key_info(&self, key: &str, info: &KeyInfo) -> Result<(), EngineError> {
        let json = serde_json::to_vec_pretty(info).unwrap_or_default();
        write_atomic(&self.layout.key_info(&info.stage, key), &json)
    }
    pub fn latest(&self, stage: &str) -> Option<String> {
        let text = std::fs::read_to_string(self.layout.latest(stage)).ok()?;
        Some(text.trim().to_string()).filter(|k| !k.is_empty())
    }
    pub fn set_latest(&self, stage: &str, key: &str) -> Result<(), EngineError> {
        write_atomic(&self.layout.latest(stage), format!("{key}\n").as_bytes())
    }

    /// Reads the complete shards of a key (for a shard count), optionally only some shards,
    /// decoding only `columns` (empty: all).
    pub fn read_parts(
        &self,
        stage: &str,
        key: &str,
        shards: &[ShardSpec],
        rejections: bool,
        columns: &[&str],
    ) -> Result<Vec<RecordBatch>, EngineError> {
        let mut batches = Vec::new();
        for path in self.checked_parts(stage, key, shards, rejections)? {
            batches.extend(read_parquet_columns(&path, columns)?);
        }
        Ok(batches)
    }

    /// The table files of complete shards of a key, each checked against its record first.
    pub fn checked_parts(
        &self,
        stage: &str,
        key: &str,
        shards: &[ShardSpec],
        rejections: bool,
    ) -> Result<Vec<PathBuf>, EngineError> {
        shards
            .iter()
            .map(|shard| match self.shard_state(stage, key, *shard) {
                ShardState::Corrupt(problem) => {
                    Err(EngineError::CorruptShard { stage: stage.into(), shard: shard.to_string(), problem })
                }
                _ if rejections => Ok(self.layout.rejections_part(stage, key, *shard)),
                _ => Ok(self.layout.part(stage, key, *shard)),
            })
            .collect()
    }
}

const ENOLCK: i32 = 37;
const EOPNOTSUPP: i32 = 95;

fn unlocked(path: &Path, e: &std::io::Error) -> ShardLock {
    tracing::warn!(lock = %path.display(), "the cache's filesystem does not support file locks ({e}): running unlocked, so concurrent runs on this cache are not safe");
    ShardLock { _file: None }
}

fn remove_if_present(path: &Path) -> Result<(), EngineError> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(EngineError::io(path, e)),
        _ => Ok(()),
    }
}

/// Writes bytes to `path` through a temp file in the same directory and a rename; on
/// failure (e.g. a full disk) the temp file is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EngineError> {
    let (tmp, mut file) = temp_beside(path)?;
    let written = file.write_all(bytes).and_then(|_| file.sync_all()).map_err(|e| EngineError::io(&tmp, e));
    drop(file);
    let published = written.and_then(|_| std::fs::rename(&tmp, path).map_err(|e| EngineError::io(path, e)));
    if published.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    published
}

fn temp_beside(path: &Path) -> Result<(PathBuf, std::fs::File), EngineError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| EngineError::io(dir, e))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    // Unique per process *and* call: cluster tasks on different nodes may share a pid and
    // write the same metadata file (key.json, the fingerprint memo) at the same moment.
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let nonce = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let nanos =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    let tmp = dir.join(CacheLayout::temp_name(&name, std::process::id(), nanos, nonce));
    let file = std::fs::File::create(&tmp).map_err(|e| EngineError::io(&tmp, e))?;
    Ok((tmp, file))
}

fn writer_properties() -> WriterProperties {
    // Fixed properties (and parquet-rs's fixed `created_by`) keep files bit-identical for
    // identical tables. Snappy: readable by every Parquet reader, cheap to decode.
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_max_row_group_row_count(Some(64 * 1024))
        .build()
}

/// Encodes `table` as Parquet and publishes it atomically at `path`; returns the file's digest.
pub fn write_parquet_atomic(path: &Path, table: &RecordBatch) -> Result<FileDigest, EngineError> {
    let parquet_error =
        |e: parquet::errors::ParquetError| EngineError::Parquet { path: path.to_path_buf(), message: e.to_string() };
    let mut writer =
        ArrowWriter::try_new(Vec::new(), table.schema(), Some(writer_properties())).map_err(parquet_error)?;
    writer.write(table).map_err(parquet_error)?;
    let bytes = writer.into_inner().map_err(parquet_error)?;
    write_atomic(path, &bytes)?;
    Ok(FileDigest::of(&bytes))
}

pub fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, EngineError> {
    read_parquet_columns(path, &[])
}

/// [`read_parquet`] decoding only the named top-level columns (empty: all); a name the
/// file lacks is an error naming the file and the column.
pub fn read_parquet_columns(path: &Path, columns: &[&str]) -> Result<Vec<RecordBatch>, EngineError> {
    let parquet_error = |message: String| EngineError::Parquet { path: path.to_path_buf(), message };
    let file = std::fs::File::open(path).map_err(|e| EngineError::io(path, e))?;
    let mut builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| parquet_error(e.to_string()))?;
    if !columns.is_empty() {
        let schema = builder.schema().clone();
        let indices: Vec<usize> = columns
            .iter()
            .map(|c| schema.index_of(c).map_err(|_| parquet_error(format!("no column `{c}`"))))
            .collect::<Result<_, _>>()?;
        let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), indices);
        builder = builder.with_projection(mask);
    }
    let reader = builder.build().map_err(|e| parquet_error(e.to_string()))?;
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
            return Err(format!(
                "column `{}` {:?} does not match declared `{}` {:?}",
                g.name(),
                g.data_type(),
                d.name(),
                d.data_type()
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{BinaryArray, StringArray};
    use arrow::datatypes::{DataType, Field, Schema};

    #[test]
    fn a_projection_decodes_only_its_columns() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.parquet");
        let schema = Arc::new(Schema::new(vec![
            Field::new("identity", DataType::Utf8, false),
            Field::new("mesh", DataType::Binary, false),
        ]));
        let big = vec![7u8; 1 << 16];
        let table = RecordBatch::try_new(
            schema,
            vec![
                Arc::new(StringArray::from(vec!["a", "b"])),
                Arc::new(BinaryArray::from(vec![big.as_slice(), big.as_slice()])),
            ],
        )
        .unwrap();
        write_parquet_atomic(&path, &table).unwrap();
        let projected = read_parquet_columns(&path, &["identity"]).unwrap();
        assert_eq!(projected[0].schema().fields().len(), 1);
        assert_eq!(projected[0].column(0).as_any().downcast_ref::<StringArray>().unwrap().value(1), "b");
        assert_eq!(read_parquet_columns(&path, &[]).unwrap()[0].num_columns(), 2);
        let err = read_parquet_columns(&path, &["idnetity"]).unwrap_err().to_string();
        assert!(err.contains("t.parquet") && err.contains("no column `idnetity`"), "{err}");
    }
}
