//! The interface every stage implements. A stage declares what it is and turns one shard
//! of items into one shard of rows; the engine does everything else (keys, cache,
//! sharding, parallelism, progress, logging).

use crate::context::{RunContext, ShardContext};
use crate::error::StageError;
use arrow::datatypes::SchemaRef;
use arrow::record_batch::RecordBatch;
use serde::{de::DeserializeOwned, Serialize};
use std::path::PathBuf;

/// Every output table has this column (utf8, not null)...
pub const IDENTITY_COLUMN: &str = "identity";
/// ...and per-expression tables this one (utf8, not null).
pub const EXPRESSION_COLUMN: &str = "expression";

pub trait Stage: Send + Sync + 'static {
    /// The typed config section `<NAME>:`. Use `#[serde(deny_unknown_fields, default)]`:
    /// the struct, with its doc comments, *is* the documentation of the section.
    type Config: Serialize + DeserializeOwned + Default;

    const NAME: &'static str;
    /// Bump whenever the outputs would change for the same inputs: the cache key includes it.
    const CODE_VERSION: u32;
    const UPSTREAM: &'static [&'static str];
    const KIND: StageKind = StageKind::Sharded;
    /// Whether `rhpipe run` without `stage=` runs it. A stage no other stage reads that is
    /// expensive and wanted only sometimes (training) says `false`: it runs when named.
    const RUNS_BY_DEFAULT: bool = true;
    /// Top-level config keys, besides the stage's own section, that its outputs depend on.
    const GLOBAL_PARAMS: &'static [&'static str] = &[];

    /// Per upstream stage, the only columns [`Stage::run_shard`] reads of it (an upstream not
    /// listed: all). The engine decodes just these, so a stage that needs a few small columns
    /// of an upstream with meshes (the report of `register`'s scores) never holds the meshes.
    /// Name `identity` (and `expression`) where the engine needs them: a sharded stage
    /// reading another shard count, items taken from the first upstream.
    const UPSTREAM_COLUMNS: &'static [(&'static str, &'static [&'static str])] = &[];

    /// (upstream stage, binary column) pairs that [`Stage::run_shard`] reads one value at a
    /// time, through [`ShardContext::streamed`], instead of from the upstream batches: the
    /// engine leaves them out of the batches and reads a value from the shard's Parquet file
    /// when asked. A stage that uses one large value at a time (a mesh to render) then holds
    /// one, not every value of its shard (`crate::streamed`).
    const UPSTREAM_STREAMED: &'static [(&'static str, &'static str)] = &[];

    fn output_schema(&self) -> SchemaRef;

    /// Files whose content the outputs depend on (for a source stage, the dataset). Their
    /// fingerprints enter the cache key; the engine hashes them and memoizes the hashes.
    fn input_files(&self, _ctx: &RunContext, _config: &Self::Config) -> Result<Vec<PathBuf>, StageError> {
        Ok(Vec::new())
    }

    /// A source stage lists its items (and whatever it could not even list, as rejections).
    /// `None` (the default) means: the items are the accepted rows of the first upstream.
    fn discover(&self, _ctx: &RunContext, _config: &Self::Config) -> Result<Option<Discovery>, StageError> {
        Ok(None)
    }

    /// Turns one shard of items (sorted by identity) into output rows and rejections.
    /// Per-item failures are rejections; an `Err` fails the whole shard (nothing written).
    fn run_shard(&self, ctx: &ShardContext, config: &Self::Config, items: &[Item]) -> Result<ShardOutput, StageError>;

    /// Whether [`Stage::summary`] says anything: the engine reads the whole output for it,
    /// so stages without a summary must not pay for that on every run.
    const HAS_SUMMARY: bool = false;

    /// The output columns [`Stage::summary`] reads (empty: all). The engine reads only
    /// these, so a summary over a few small columns stays cheap however large the other
    /// columns (meshes) grow.
    const SUMMARY_COLUMNS: &'static [&'static str] = &[];

    /// A few lines for the user after a run, computed from the whole output (every shard);
    /// `None` (the default) prints nothing beyond the row counts. Set `HAS_SUMMARY`.
    fn summary(&self, _config: &Self::Config, _output: &[RecordBatch]) -> Option<String> {
        None
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageKind {
    /// One output shard per input shard, identities partitioned by [`crate::shard_of`].
    Sharded,
    /// Reads every upstream shard and writes one output (e.g. `report`).
    Global,
}

/// An identity with the expressions a stage should process.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Item {
    pub identity: String,
    pub expressions: Vec<String>,
}

#[derive(Debug, Default)]
pub struct Discovery {
    pub items: Vec<Item>,
    pub rejections: Vec<Rejection>,
}

#[derive(Debug)]
pub struct ShardOutput {
    pub table: RecordBatch,
    pub rejections: Vec<Rejection>,
}

/// Why an item was not accepted. The engine drops every output row a rejection covers, so
/// downstream stages see accepted items only.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Rejection {
    pub identity: String,
    /// The expression at fault, when there is one.
    pub expression: Option<String>,
    /// Whether the whole identity is out (always true when `expression` is `None`); an
    /// expression-level rejection only drops that expression's rows.
    pub whole_identity: bool,
    /// A short, stable, machine-readable reason (`checksum_mismatch`, `corrupt_image`, ...).
    pub code: String,
    /// What went wrong, naming the file, the identity and the expression.
    pub message: String,
    /// The file (or `tar!member`) the problem is in, when there is one.
    pub source: Option<String>,
}

impl Rejection {
    /// Rejects the whole identity.
    pub fn identity(identity: impl Into<String>, code: impl Into<String>, message: impl Into<String>) -> Self {
        Rejection {
            identity: identity.into(),
            expression: None,
            whole_identity: true,
            code: code.into(),
            message: message.into(),
            source: None,
        }
    }
    /// Rejects one expression of an identity (see [`Rejection::whole_identity`] to escalate).
    pub fn expression(
        identity: impl Into<String>,
        expression: impl Into<String>,
        code: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Rejection {
            expression: Some(expression.into()),
            whole_identity: false,
            ..Rejection::identity(identity, code, message)
        }
    }
    /// The expression is at fault, and the identity cannot go on without it.
    pub fn whole_identity(mut self) -> Self {
        self.whole_identity = true;
        self
    }
    pub fn with_source(mut self, source: impl Into<String>) -> Self {
        self.source = Some(source.into());
        self
    }
    /// Whether this rejection covers the output row `(identity, expression)`; a row with
    /// no expression (a per-identity row) is covered only by a whole-identity rejection.
    pub fn covers(&self, identity: &str, expression: Option<&str>) -> bool {
        self.identity == identity
            && (self.whole_identity || (expression.is_some() && self.expression.as_deref() == expression))
    }
}
