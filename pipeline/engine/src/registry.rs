//! The stages a binary knows, in dependency order, behind one object-safe interface.

use crate::config::ConfigTree;
use crate::context::{RunContext, ShardContext, Vocabulary};
use crate::error::{did_you_mean, ConfigError, EngineError, StageError};
use crate::stage::{Discovery, Item, ShardOutput, Stage, StageKind};
use arrow::datatypes::SchemaRef;
use serde::{Deserialize, Serialize};
use serde_yaml::{Mapping, Value};
use std::path::PathBuf;

/// The top-level keys of every config (stage sections sit beside them).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct EngineConfig {
    /// Cache root (relative paths are relative to the working directory).
    pub cache: PathBuf,
    /// Number of shards identities are partitioned into (global stages always have 1).
    pub shards: u32,
    /// Worker threads; 0 means one per core.
    pub threads: usize,
    pub vocabulary: Vocabulary,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig { cache: PathBuf::from(".rhpipe/cache"), shards: 4, threads: 0, vocabulary: Vocabulary::default() }
    }
}

/// Object-safe view of a [`Stage`], with its typed config read from the tree.
pub(crate) trait DynStage: Send + Sync {
    fn name(&self) -> &'static str;
    fn code_version(&self) -> u32;
    fn upstream(&self) -> &'static [&'static str];
    /// The columns read of one upstream (empty: all), from [`Stage::UPSTREAM_COLUMNS`].
    fn upstream_columns(&self, upstream: &str) -> &'static [&'static str];
    /// The columns of one upstream read value by value, from [`Stage::UPSTREAM_STREAMED`].
    fn upstream_streamed(&self, upstream: &str) -> Vec<&'static str>;
    fn kind(&self) -> StageKind;
    fn runs_by_default(&self) -> bool;
    fn default_section(&self) -> Value;
    /// The declared params, normalized through the typed config (defaults filled in).
    fn params(&self, tree: &ConfigTree) -> Result<Value, ConfigError>;
    fn output_schema(&self) -> SchemaRef;
    fn input_files(&self, tree: &ConfigTree, ctx: &RunContext) -> Result<Vec<PathBuf>, StageError>;
    fn discover(&self, tree: &ConfigTree, ctx: &RunContext) -> Result<Option<Discovery>, StageError>;
    fn run_shard(&self, tree: &ConfigTree, ctx: &ShardContext, items: &[Item]) -> Result<ShardOutput, StageError>;
    fn has_summary(&self) -> bool;
    fn summary_columns(&self) -> &'static [&'static str];
    fn summary(&self, tree: &ConfigTree, output: &[arrow::record_batch::RecordBatch]) -> Option<String>;
}

impl<S: Stage> DynStage for S {
    fn name(&self) -> &'static str {
        S::NAME
    }
    fn code_version(&self) -> u32 {
        S::CODE_VERSION
    }
    fn upstream(&self) -> &'static [&'static str] {
        S::UPSTREAM
    }
    fn upstream_columns(&self, upstream: &str) -> &'static [&'static str] {
        S::UPSTREAM_COLUMNS.iter().find(|(name, _)| *name == upstream).map_or(&[], |(_, columns)| columns)
    }
    fn upstream_streamed(&self, upstream: &str) -> Vec<&'static str> {
        S::UPSTREAM_STREAMED.iter().filter(|(name, _)| *name == upstream).map(|(_, column)| *column).collect()
    }
    fn kind(&self) -> StageKind {
        S::KIND
    }
    fn runs_by_default(&self) -> bool {
        S::RUNS_BY_DEFAULT
    }
    fn default_section(&self) -> Value {
        serde_yaml::to_value(S::Config::default()).unwrap_or(Value::Null)
    }
    fn params(&self, tree: &ConfigTree) -> Result<Value, ConfigError> {
        let typed: S::Config = tree.section(S::NAME)?;
        let normalized = serde_yaml::to_value(&typed)
            .map_err(|e| ConfigError::Invalid { section: S::NAME.to_string(), message: e.to_string() })?;
        let mut params = Mapping::new();
        params.insert(Value::String(S::NAME.to_string()), normalized);
        for key in S::GLOBAL_PARAMS {
            let path: Vec<String> = key.split('.').map(str::to_string).collect();
            // A misspelt entry would key as `null` forever: a stale cache reused silently.
            let value = tree.get(&path).cloned().ok_or_else(|| ConfigError::Invalid {
                section: S::NAME.to_string(),
                message: format!(
                    "the stage declares global parameter `{key}` (GLOBAL_PARAMS), which is not a config key"
                ),
            })?;
            params.insert(Value::String(key.to_string()), value);
        }
        Ok(Value::Mapping(params))
    }
    fn output_schema(&self) -> SchemaRef {
        Stage::output_schema(self)
    }
    fn input_files(&self, tree: &ConfigTree, ctx: &RunContext) -> Result<Vec<PathBuf>, StageError> {
        Stage::input_files(self, ctx, &tree.section(S::NAME)?)
    }
    fn discover(&self, tree: &ConfigTree, ctx: &RunContext) -> Result<Option<Discovery>, StageError> {
        Stage::discover(self, ctx, &tree.section(S::NAME)?)
    }
    fn run_shard(&self, tree: &ConfigTree, ctx: &ShardContext, items: &[Item]) -> Result<ShardOutput, StageError> {
        Stage::run_shard(self, ctx, &tree.section(S::NAME)?, items)
    }
    fn has_summary(&self) -> bool {
        S::HAS_SUMMARY
    }
    fn summary_columns(&self) -> &'static [&'static str] {
        S::SUMMARY_COLUMNS
    }
    fn summary(&self, tree: &ConfigTree, output: &[arrow::record_batch::RecordBatch]) -> Option<String> {
        Stage::summary(self, &tree.section(S::NAME).ok()?, output)
    }
}

#[derive(Default)]
pub struct Registry {
    pub(crate) stages: Vec<Box<dyn DynStage>>,
    /// The default `vocabulary:` of the configs (the dataset's: the engine knows none).
    vocabulary: Vocabulary,
}

impl Registry {
    pub fn new() -> Self {
        Registry::default()
    }

    /// Adds a stage. Its upstream stages must already be registered, which makes the
    /// registration order a topological order (and rules out cycles by construction).
    pub fn register<S: Stage>(&mut self, stage: S) -> &mut Self {
        for up in S::UPSTREAM {
            assert!(
                self.stages.iter().any(|s| s.name() == *up),
                "stage `{}` registered before its upstream `{up}`",
                S::NAME
            );
        }
        assert!(self.stages.iter().all(|s| s.name() != S::NAME), "stage `{}` registered twice", S::NAME);
        self.stages.push(Box::new(stage));
        self
    }

    /// The dataset's expressions and neutral: the default of `vocabulary:`.
    pub fn with_vocabulary(&mut self, vocabulary: Vocabulary) -> &mut Self {
        self.vocabulary = vocabulary;
        self
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.stages.iter().map(|s| s.name()).collect()
    }

    /// The built-in defaults: the engine's top-level keys and every stage's section.
    pub fn default_config(&self) -> Value {
        let engine = EngineConfig { vocabulary: self.vocabulary.clone(), ..EngineConfig::default() };
        let mut root = match serde_yaml::to_value(engine) {
            Ok(Value::Mapping(map)) => map,
            _ => Mapping::new(),
        };
        for stage in &self.stages {
            root.insert(Value::String(stage.name().to_string()), stage.default_section());
        }
        Value::Mapping(root)
    }

    pub(crate) fn index_of(&self, name: &str) -> Result<usize, EngineError> {
        self.stages.iter().position(|s| s.name() == name).ok_or_else(|| EngineError::UnknownStage {
            name: name.to_string(),
            suggestion: did_you_mean(name, self.names()),
            known: self.names().join(", "),
        })
    }

    /// `name` and everything upstream of it, in topological order.
    pub(crate) fn with_ancestors(&self, name: &str) -> Result<Vec<usize>, EngineError> {
        let mut wanted = vec![false; self.stages.len()];
        wanted[self.index_of(name)?] = true;
        for i in (0..self.stages.len()).rev() {
            if wanted[i] {
                for up in self.stages[i].upstream() {
                    wanted[self.index_of(up)?] = true;
                }
            }
        }
        Ok((0..self.stages.len()).filter(|&i| wanted[i]).collect())
    }
}
