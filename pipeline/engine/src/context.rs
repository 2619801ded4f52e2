//! What a stage can see while it runs.

use arrow::record_batch::RecordBatch;
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::shard::ShardSpec;
use crate::streamed::StreamedColumn;

/// `vocabulary:` — the expression names of the dataset and which one is the neutral.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vocabulary {
    /// Every identity must have all of these (order is the order of output rows).
    pub expressions: Vec<String>,
    /// The expression every other one is registered from.
    pub neutral: String,
}

impl Default for Vocabulary {
    /// None: the engine knows no dataset. A binary's registry gives its dataset's
    /// (`Registry::with_vocabulary`); an empty one fails validation.
    fn default() -> Self {
        Vocabulary { expressions: Vec::new(), neutral: String::new() }
    }
}

impl Vocabulary {
    pub fn validate(&self) -> Result<(), String> {
        if self.expressions.is_empty() {
            return Err("vocabulary.expressions is empty".to_string());
        }
        let mut seen = std::collections::BTreeSet::new();
        for name in &self.expressions {
            // Expressions become file names (`<identity>/<expression>.<ext>`): a safe name
            // without '.', so the extension is unambiguous.
            if let Err(why) = crate::names::check_name(name) {
                return Err(format!("expression name `{name}`: {why}"));
            }
            if name.contains('.') {
                return Err(format!("expression name `{name}` must contain no '.'"));
            }
            if !seen.insert(name) {
                return Err(format!("expression `{name}` is listed twice in vocabulary.expressions"));
            }
        }
        if !seen.contains(&self.neutral) {
            return Err(format!("vocabulary.neutral `{}` is not one of vocabulary.expressions", self.neutral));
        }
        Ok(())
    }

    pub fn contains(&self, expression: &str) -> bool {
        self.expressions.iter().any(|e| e == expression)
    }

    /// Position in the vocabulary, for ordering rows.
    pub fn position(&self, expression: &str) -> usize {
        self.expressions.iter().position(|e| e == expression).unwrap_or(usize::MAX)
    }
}

/// Run-wide facts, the same for every shard.
#[derive(Debug)]
pub struct RunContext {
    pub vocabulary: Vocabulary,
    /// SHA-256 of every input file the stage declared, by the path it declared.
    pub(crate) input_hashes: BTreeMap<PathBuf, String>,
}

impl RunContext {
    pub fn new(vocabulary: Vocabulary) -> Self {
        RunContext { vocabulary, input_hashes: BTreeMap::new() }
    }

    /// The SHA-256 (lowercase hex) the engine computed for a declared input file, so a
    /// stage that verifies checksums does not hash the same bytes twice.
    pub fn input_sha256(&self, path: &Path) -> Option<&str> {
        self.input_hashes.get(path).map(String::as_str)
    }
}

/// A stage asked for the rows of a stage it does not declare in `UPSTREAM`.
#[derive(Debug, thiserror::Error)]
#[error("reads upstream `{name}`, which the stage does not declare in UPSTREAM (declared: {declared})")]
pub struct UndeclaredUpstream {
    pub name: String,
    pub declared: String,
}

/// A stage asked for a streamed column it does not declare in `UPSTREAM_STREAMED`.
#[derive(Debug, thiserror::Error)]
#[error("reads `{name}` value by value, which the stage does not declare in UPSTREAM_STREAMED (declared: {declared})")]
pub struct UndeclaredStreamed {
    /// `stage.column`
    pub name: String,
    pub declared: String,
}

/// One shard's view: its selector, the upstream rows of its identities, a progress ticker.
pub struct ShardContext<'a> {
    pub run: &'a RunContext,
    pub shard: ShardSpec,
    pub(crate) upstream: BTreeMap<String, Vec<RecordBatch>>,
    /// (upstream, column) -> the column read value by value.
    pub(crate) streamed: BTreeMap<(String, String), StreamedColumn>,
    pub(crate) progress: &'a ProgressBar,
}

impl ShardContext<'_> {
    /// The accepted rows of an upstream stage for this shard's identities (all identities
    /// for a global stage). Only a stage's declared `UPSTREAM` can be read: any other name
    /// (a typo, a stage not declared) is an error, never an empty table.
    pub fn upstream(&self, stage: &str) -> Result<&[RecordBatch], UndeclaredUpstream> {
        self.upstream.get(stage).map(Vec::as_slice).ok_or_else(|| UndeclaredUpstream {
            name: stage.to_string(),
            declared: self.upstream.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }

    /// A column of an upstream that the stage declares in `UPSTREAM_STREAMED`: its values by
    /// the row of the upstream batches ([`ShardContext::upstream`]) they belong to. Any other
    /// (stage, column) is an error.
    pub fn streamed(&self, stage: &str, column: &str) -> Result<&StreamedColumn, UndeclaredStreamed> {
        self.streamed.get(&(stage.to_string(), column.to_string())).ok_or_else(|| UndeclaredStreamed {
            name: format!("{stage}.{column}"),
            declared: self.streamed.keys().map(|(s, c)| format!("{s}.{c}")).collect::<Vec<_>>().join(", "),
        })
    }

    /// Call once per finished item (identity) to feed the progress bar.
    pub fn tick(&self, items: u64) {
        self.progress.inc(items);
    }
}
