//! Checking a shard's two tables against its completion record — remembered across
//! processes, so that `dag`, `status` and a cached re-run do not re-hash the whole cache.
//!
//! Hashing every table on every command grows with the cache's bytes: on a 512-identity
//! fixture (9.5 GB) `rhpipe dag` spent 5–6 s hashing. So, as git's index does for the work
//! tree, a successful check is remembered beside the record (`part-<i>-of-<n>.verified.json`)
//! with each table's device, inode, size, mtime and ctime. A later process that finds both
//! tables with the same stat, and the same digests in the record, trusts them unread. Any
//! write to a file moves its mtime *and* its ctime (which no user can set back, unlike mtime);
//! a replaced or restored file has another inode; a recomputed shard has a new record. So
//! what the memo trusts is what was hashed.
//!
//! The racy case: a file written, hashed and then altered again within one tick of the
//! filesystem's clock keeps its stat. So only tables whose last change is at least
//! [`SETTLE`] older than this host's clock are remembered; younger ones are hashed again by
//! the next process. (On a network filesystem whose clock runs behind this host's, that
//! window is the server's timestamp tick — milliseconds — as for git.)

use crate::store::{write_atomic, FileDigest};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// How old a table's last change must be before its check is remembered.
pub const SETTLE: Duration = Duration::from_secs(2);

/// How a check came out when it passed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Checked {
    /// Both tables were read and hashed.
    Hashed,
    /// An earlier process hashed both, and neither has changed since (by stat).
    Remembered,
}

/// What was seen of one table when it was hashed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct SeenTable {
    digest: FileDigest,
    stat: FileStat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
struct FileStat {
    device: u64,
    inode: u64,
    mtime_ns: i128,
    ctime_ns: i128,
}

impl FileStat {
    fn of(meta: &std::fs::Metadata) -> Self {
        use std::os::unix::fs::MetadataExt;
        let ns = |s: i64, n: i64| s as i128 * 1_000_000_000 + n as i128;
        FileStat {
            device: meta.dev(),
            inode: meta.ino(),
            mtime_ns: ns(meta.mtime(), meta.mtime_nsec()),
            ctime_ns: ns(meta.ctime(), meta.ctime_nsec()),
        }
    }
    /// Whether the file's last change is at least `settle` older than the clock now.
    fn settled(&self, settle: Duration) -> bool {
        let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i128).unwrap_or(0);
        now - self.mtime_ns.max(self.ctime_ns) >= settle.as_nanos() as i128
    }
}

/// Checks `tables` (path, what the record says of it) of one shard: by its memo (at `memo`,
/// [`crate::layout::CacheLayout::verified`]) when both are unchanged since an earlier check,
/// else by hashing them (and then remembering the result if both have settled). The error
/// says what is wrong, naming the file.
pub fn check_tables(memo: &Path, tables: [(&Path, &FileDigest); 2], settle: Duration) -> Result<Checked, String> {
    let remembered: Option<[SeenTable; 2]> =
        std::fs::read(memo).ok().and_then(|bytes| serde_json::from_slice(&bytes).ok());
    let mut seen = Vec::with_capacity(2);
    for (path, expected) in tables {
        let meta = std::fs::metadata(path).map_err(|e| format!("{}: {e}", path.display()))?;
        seen.push(SeenTable { digest: expected.clone(), stat: FileStat::of(&meta) });
    }
    if remembered.as_ref().is_some_and(|r| r.as_slice() == seen.as_slice()) {
        return Ok(Checked::Remembered);
    }
    let mut settled = true;
    for ((path, expected), before) in tables.into_iter().zip(&seen) {
        let after = hash_file(path, expected)?;
        // Changed while it was read: correct as hashed, but not a state to remember.
        settled &= after == before.stat && after.settled(settle);
    }
    if settled {
        let json = serde_json::to_vec_pretty(&seen).unwrap_or_default();
        if let Err(e) = write_atomic(memo, &json) {
            tracing::debug!(memo = %memo.display(), "verification not remembered: {e}");
        }
    }
    Ok(Checked::Hashed)
}

/// Hashes a file against its recorded size and BLAKE3; returns its stat after reading.
fn hash_file(path: &Path, expected: &FileDigest) -> Result<FileStat, String> {
    let at = |e: std::io::Error| format!("{}: {e}", path.display());
    let file = std::fs::File::open(path).map_err(at)?;
    let size = file.metadata().map_err(at)?.len();
    if size != expected.bytes {
        return Err(format!(
            "{}: {size} bytes, but its completion record says {} (truncated or replaced)",
            path.display(),
            expected.bytes
        ));
    }
    let mut reader = std::io::BufReader::with_capacity(1 << 20, file);
    let mut hasher = blake3::Hasher::new();
    std::io::copy(&mut reader, &mut hasher).map_err(at)?;
    let actual = hasher.finalize().to_hex().to_string();
    if actual != expected.blake3 {
        return Err(format!(
            "{}: BLAKE3 {} differs from its completion record's {} (the file was altered)",
            path.display(),
            &actual[..12],
            expected.blake3.get(..12).unwrap_or("?")
        ));
    }
    Ok(FileStat::of(&reader.into_inner().metadata().map_err(at)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn table(dir: &Path, name: &str, bytes: &[u8]) -> (PathBuf, FileDigest) {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        (path, FileDigest::of(bytes))
    }

    #[test]
    fn a_settled_check_is_remembered_until_a_table_changes() {
        let dir = tempfile::tempdir().unwrap();
        let memo = dir.path().join("part-0-of-1.verified.json");
        let (a, a_digest) = table(dir.path(), "a.parquet", b"first table");
        let (b, b_digest) = table(dir.path(), "b.parquet", b"second");
        let check = |settle| check_tables(&memo, [(&a, &a_digest), (&b, &b_digest)], settle);

        // Just written: hashed, and not remembered (the racy window).
        assert_eq!(check(SETTLE), Ok(Checked::Hashed));
        assert!(!memo.exists());
        assert_eq!(check(Duration::ZERO), Ok(Checked::Hashed));
        assert!(memo.exists());
        assert_eq!(check(SETTLE), Ok(Checked::Remembered));

        // The same size, another byte, and the mtime set back: the ctime still moved.
        let mtime = std::fs::metadata(&a).unwrap().modified().unwrap();
        std::thread::sleep(Duration::from_millis(30));
        std::fs::write(&a, b"first tablE").unwrap();
        std::fs::File::options().write(true).open(&a).unwrap().set_modified(mtime).unwrap();
        let err = check(Duration::ZERO).unwrap_err();
        assert!(err.contains("a.parquet") && err.contains("altered"), "{err}");

        // Restored bytes are hashed again (never trusted by the old memo), then remembered.
        std::fs::write(&a, b"first table").unwrap();
        assert_eq!(check(Duration::ZERO), Ok(Checked::Hashed));
        assert_eq!(check(Duration::ZERO), Ok(Checked::Remembered));

        // A record with other digests (a recomputed shard) is not vouched for by the memo.
        let other = FileDigest { bytes: 6, blake3: b_digest.blake3.replace(|c: char| c != '0', "0") };
        let err = check_tables(&memo, [(&a, &a_digest), (&b, &other)], Duration::ZERO).unwrap_err();
        assert!(err.contains("b.parquet") && err.contains("altered"), "{err}");
        std::fs::remove_file(&b).unwrap();
        assert!(check(Duration::ZERO).unwrap_err().contains("b.parquet"));
    }
}
