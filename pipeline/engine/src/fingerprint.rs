//! Content fingerprints of input files, memoized.
//!
//! The cache key uses the SHA-256 of each input file's content, so a copied or re-cloned
//! dataset keeps its key. Hashing a whole release on every `rhpipe dag` would be slow, so
//! hashes are memoized in `<cache>/fingerprints-v1.json`, keyed by the absolute path and
//! validated by size and modification time (a file that changed is hashed again).

use crate::error::EngineError;
use crate::store::write_atomic;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct MemoEntry {
    size: u64,
    mtime_ns: i128,
    sha256: String,
}

pub struct FingerprintMemo {
    path: PathBuf,
    entries: Mutex<BTreeMap<String, MemoEntry>>,
    dirty: Mutex<bool>,
}

impl FingerprintMemo {
    /// Loads the memo of a cache root (a missing or unreadable memo is just empty).
    pub fn open(cache_root: &Path) -> Self {
        let path = cache_root.join(crate::layout::FINGERPRINT_MEMO);
        let entries =
            std::fs::read(&path).ok().and_then(|bytes| serde_json::from_slice(&bytes).ok()).unwrap_or_default();
        FingerprintMemo { path, entries: Mutex::new(entries), dirty: Mutex::new(false) }
    }

    /// SHA-256 of the file's content, lowercase hex.
    pub fn sha256(&self, file: &Path) -> Result<String, EngineError> {
        let meta = std::fs::metadata(file).map_err(|e| EngineError::io(file, e))?;
        let mtime_ns = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_nanos() as i128)
            .unwrap_or(-1);
        let absolute = std::path::absolute(file).unwrap_or_else(|_| file.to_path_buf()).display().to_string();
        if let Some(entry) = self.lock_entries().get(&absolute) {
            if entry.size == meta.len() && entry.mtime_ns == mtime_ns && mtime_ns >= 0 {
                return Ok(entry.sha256.clone());
            }
        }
        let sha256 = sha256_file(file)?;
        self.lock_entries().insert(absolute, MemoEntry { size: meta.len(), mtime_ns, sha256: sha256.clone() });
        *self.dirty.lock().unwrap_or_else(|p| p.into_inner()) = true;
        Ok(sha256)
    }

    /// Writes the memo back if anything was added (atomically; a lost race only costs a
    /// re-hash next time).
    pub fn save(&self) -> Result<(), EngineError> {
        if !*self.dirty.lock().unwrap_or_else(|p| p.into_inner()) {
            return Ok(());
        }
        let bytes = serde_json::to_vec(&*self.lock_entries()).unwrap_or_default();
        write_atomic(&self.path, &bytes)
    }

    fn lock_entries(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, MemoEntry>> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner())
    }
}

pub fn sha256_file(file: &Path) -> Result<String, EngineError> {
    let mut reader = std::fs::File::open(file).map_err(|e| EngineError::io(file, e))?;
    let mut hasher = Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = reader.read(&mut buffer).map_err(|e| EngineError::io(file, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
    }
    Ok(hex::encode(hasher.finalize()))
}
