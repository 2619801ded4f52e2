//! The cache's folder and file naming, in one place ([`CacheLayout`]):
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
//!                                        is what makes a shard complete; it holds the
//!                                        size and BLAKE3 hash of both tables
//!       part-<i>-of-<n>.verified.json    memo of a passed check of both tables against
//!                                        the record, by stat (`crate::verification`)
//!       part-<i>-of-<n>.lock             advisory lock of the process computing the shard
//! ```
//! Temporary files are `.tmp-<final name>.<pid>.<nanos>.<n>` beside their final name.

use crate::shard::ShardSpec;
use std::path::{Path, PathBuf};

/// Version of this layout and of the completion records; in every stage directory's name.
/// 2: completion records carry the size and BLAKE3 hash of both tables.
pub const FORMAT_VERSION: u32 = 2;

/// The memo of input-file hashes, at the cache root.
pub const FINGERPRINT_MEMO: &str = "fingerprints-v1.json";

const RECORD_SUFFIX: &str = ".done.json";

/// Where everything of a cache lives.
#[derive(Debug, Clone)]
pub struct CacheLayout {
    root: PathBuf,
}

impl CacheLayout {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        CacheLayout { root: root.into() }
    }
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// What a stage's output files look like, for messages.
    pub fn outputs_pattern(&self) -> String {
        format!("{}/<stage>-v{FORMAT_VERSION}/<key>/part-*.parquet", self.root.display())
    }
    pub fn stage_dir(&self, stage: &str) -> PathBuf {
        self.root.join(format!("{stage}-v{FORMAT_VERSION}"))
    }
    pub fn latest(&self, stage: &str) -> PathBuf {
        self.stage_dir(stage).join("LATEST")
    }
    pub fn key_dir(&self, stage: &str, key: &str) -> PathBuf {
        self.stage_dir(stage).join(key)
    }
    pub fn key_info(&self, stage: &str, key: &str) -> PathBuf {
        self.key_dir(stage, key).join("key.json")
    }
    pub fn config(&self, stage: &str, key: &str) -> PathBuf {
        self.key_dir(stage, key).join("config.yaml")
    }
    pub fn overrides(&self, stage: &str, key: &str) -> PathBuf {
        self.key_dir(stage, key).join("overrides.yaml")
    }
    pub fn rejections_dir(&self, stage: &str, key: &str) -> PathBuf {
        self.key_dir(stage, key).join("rejections")
    }
    pub fn part(&self, stage: &str, key: &str, shard: ShardSpec) -> PathBuf {
        self.key_dir(stage, key).join(format!("{}.parquet", shard.file_stem()))
    }
    pub fn rejections_part(&self, stage: &str, key: &str, shard: ShardSpec) -> PathBuf {
        self.rejections_dir(stage, key).join(format!("{}.parquet", shard.file_stem()))
    }
    pub fn record(&self, stage: &str, key: &str, shard: ShardSpec) -> PathBuf {
        self.key_dir(stage, key).join(format!("{}{RECORD_SUFFIX}", shard.file_stem()))
    }
    pub fn verified(&self, stage: &str, key: &str, shard: ShardSpec) -> PathBuf {
        self.key_dir(stage, key).join(format!("{}.verified.json", shard.file_stem()))
    }
    pub fn lock(&self, stage: &str, key: &str, shard: ShardSpec) -> PathBuf {
        self.key_dir(stage, key).join(format!("{}.lock", shard.file_stem()))
    }

    /// The shard a completion record's file name is of.
    pub fn record_shard(file_name: &str) -> Option<ShardSpec> {
        let rest = file_name.strip_suffix(RECORD_SUFFIX)?.strip_prefix("part-")?;
        let (i, n) = rest.split_once("-of-")?;
        let spec = ShardSpec { index: i.parse().ok()?, count: n.parse().ok()? };
        (spec.index < spec.count).then_some(spec)
    }

    /// Whether `file_name` is a temporary file of one of the shard's files.
    pub fn is_temp_of(file_name: &str, shard: ShardSpec) -> bool {
        file_name.starts_with(".tmp-") && file_name.contains(&format!("{}.", shard.file_stem()))
    }

    /// The temporary name a file is written under before its rename into place.
    pub fn temp_name(final_name: &str, pid: u32, nanos: u32, nonce: u64) -> String {
        format!(".tmp-{final_name}.{pid}.{nanos}.{nonce}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_names_round_trip_and_temp_files_are_recognised() {
        let layout = CacheLayout::new("/c");
        let shard = ShardSpec { index: 1, count: 3 };
        let record = layout.record("align", "k", shard);
        assert_eq!(record, Path::new("/c/align-v2/k/part-1-of-3.done.json"));
        assert_eq!(layout.verified("align", "k", shard), Path::new("/c/align-v2/k/part-1-of-3.verified.json"));
        assert_eq!(CacheLayout::record_shard(&record.file_name().unwrap().to_string_lossy()), Some(shard));
        assert_eq!(CacheLayout::record_shard("part-3-of-3.done.json"), None);
        let temp = CacheLayout::temp_name("part-1-of-3.parquet", 7, 8, 9);
        assert!(
            CacheLayout::is_temp_of(&temp, shard) && !CacheLayout::is_temp_of(&temp, ShardSpec { index: 0, count: 3 })
        );
    }
}
