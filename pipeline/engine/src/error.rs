//! The engine's error types. Every variant names the thing it is about (file, stage, key),
//! so the binary can print it as it is.

use std::path::PathBuf;

/// An error a stage returns for a whole shard (per-item problems are rejections instead).
pub type StageError = Box<dyn std::error::Error + Send + Sync>;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot parse override `{text}`: {reason}")]
    BadOverride { text: String, reason: String },
    #[error("unknown config key `{key}` (in {origin}){}", suggestion.as_ref().map(|s| format!("; did you mean `{s}`?")).unwrap_or_default())]
    UnknownKey { key: String, origin: String, suggestion: Option<String> },
    #[error("config key `{key}` already exists (in {origin}); set it with `{key}=...` instead of `+{key}=...`")]
    KeyExists { key: String, origin: String },
    #[error("`~{key}={expected}`: the key has value {actual}, not {expected}")]
    DeleteMismatch { key: String, expected: String, actual: String },
    #[error("config section `{section}` is invalid: {message}")]
    Invalid { section: String, message: String },
    #[error("cannot read manifest {path}: {message}")]
    Manifest { path: PathBuf, message: String },
}

/// What a stage was doing when it failed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StagePhase {
    ListingInputs,
    DiscoveringItems,
    /// Running a shard (`i/n`), or reading its upstream rows.
    Shard(String),
}

impl std::fmt::Display for StagePhase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StagePhase::ListingInputs => f.write_str("listing inputs"),
            StagePhase::DiscoveringItems => f.write_str("discovering items"),
            StagePhase::Shard(shard) => write!(f, "shard {shard}"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Parquet { path: PathBuf, message: String },
    /// A stage asked a streamed column for a row of the upstream batches it was not handed.
    #[error("streamed column `{column}` has no row {row} in upstream batch {batch}")]
    NoStreamedRow { column: String, batch: usize, row: usize },
    #[error("unknown stage `{name}`{}; stages: {known}", suggestion.as_ref().map(|s| format!(" (did you mean `{s}`?)")).unwrap_or_default())]
    UnknownStage { name: String, suggestion: Option<String>, known: String },
    #[error("stage `{stage}` needs `{upstream}`, which is not cached for this config ({status})\nhint: drop `only=true` to compute it, or run `rhpipe run stage={upstream} ...` first")]
    UpstreamNotCached { stage: String, upstream: String, status: String },
    #[error("stage `{stage}` has no complete output for this config ({status})\nhint: run `rhpipe run stage={stage} ...` first")]
    NotCached { stage: String, status: String },
    /// The stage's own error, kept typed (`error` downcasts to the stage's error enum).
    #[error("stage `{stage}`, {phase}: {error}")]
    StageFailed { stage: String, phase: StagePhase, error: StageError },
    #[error("cannot start {threads} worker threads: {message}")]
    ThreadPool { threads: usize, message: String },
    #[error("stage `{stage}` returned a table whose schema differs from the one it declares: {message}")]
    SchemaMismatch { stage: String, message: String },
    #[error("bad shard selector `{text}`: expected I/N with 0 <= I < N (e.g. shard=0/4)")]
    BadShardSelector { text: String },
    #[error("interrupted: the shards in flight were finished and kept; run the same command again to resume")]
    Interrupted,
    #[error("stage `{stage}`, shard {shard} is corrupt: {problem}\nhint: `rhpipe run` recomputes it (`rhpipe status` lists corrupt shards)")]
    CorruptShard { stage: String, shard: String, problem: String },
}

impl EngineError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EngineError::Io { path: path.into(), source }
    }

    /// Whether running the same command again may succeed without changing anything: an
    /// interruption, a corrupt shard (recomputed), or a passing I/O condition (a full disk,
    /// a timeout). Config errors, bad stage code and bad inputs are not.
    pub fn is_transient(&self) -> bool {
        use std::io::ErrorKind::*;
        match self {
            EngineError::Interrupted | EngineError::CorruptShard { .. } => true,
            EngineError::Io { source, .. } => matches!(
                source.kind(),
                StorageFull
                    | Interrupted
                    | TimedOut
                    | WouldBlock
                    | ResourceBusy
                    | QuotaExceeded
                    | ConnectionReset
                    | StaleNetworkFileHandle
            ),
            _ => false,
        }
    }
}

/// Levenshtein distance, for "did you mean" suggestions.
pub fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut previous: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut current = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            let substitution = previous[j] + usize::from(ca != *cb);
            current[j + 1] = substitution.min(previous[j + 1] + 1).min(current[j] + 1);
        }
        previous = current;
    }
    previous[b.len()]
}

/// The closest candidate, if it is close enough to be a plausible typo.
pub fn did_you_mean<'a>(wanted: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<String> {
    let threshold = (wanted.chars().count() / 3).max(2);
    candidates
        .into_iter()
        .map(|c| (edit_distance(wanted, c), c))
        .filter(|(d, _)| *d <= threshold)
        .min()
        .map(|(_, c)| c.to_string())
}
