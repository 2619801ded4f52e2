//! The engine: plans a run from the cache, executes what is missing on a local rayon pool.

use crate::cache_key::KEY_ALGORITHM_VERSION;
use crate::config::ConfigTree;
use crate::context::{RunContext, ShardContext};
use crate::error::{ConfigError, EngineError, StageError, StagePhase};
use crate::fingerprint::FingerprintMemo;
use crate::plan::{compute_key, stale_causes, Freshness};
use crate::registry::{DynStage, EngineConfig, Registry};
use crate::rejections::{drop_rejected_rows, rejections_table, summarize};
use crate::shard::ShardSpec;
use crate::stage::{Item, StageKind, EXPRESSION_COLUMN, IDENTITY_COLUMN};
use crate::store::{check_schema, write_atomic, CacheStore, CompletionRecord, KeyInfo};
use crate::streamed::UpstreamRead;
use arrow::array::{Array, StringArray};
use arrow::record_batch::RecordBatch;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

mod execute;

/// The fingerprint of a declared input file that does not exist.
pub const MISSING_INPUT: &str = "missing";

/// How one stage stands for the current config.
#[derive(Debug, Clone)]
pub struct StagePlan {
    pub name: &'static str,
    pub upstream: &'static [&'static str],
    pub kind: StageKind,
    pub key: String,
    pub info: KeyInfo,
    pub freshness: Freshness,
    /// The stage runs only when named (`Stage::RUNS_BY_DEFAULT` false): missing is its
    /// normal state, not something a run left undone.
    pub on_demand: bool,
}

impl StagePlan {
    /// Its freshness as `dag` and `status` show it: an on-demand stage that never ran says so.
    pub fn shown_freshness(&self) -> String {
        match (&self.freshness, self.on_demand) {
            (Freshness::Missing, true) => format!("missing (on demand: runs only as `stage={}`)", self.name),
            (freshness, _) => freshness.to_string(),
        }
    }
}

/// What `run` should do (the run-control keys of the command line).
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Run this stage and whatever upstream of it is not fresh; `None`: every stage.
    pub target: Option<String>,
    /// Run only the target (its upstream must be cached).
    pub only: bool,
    /// Run one shard of each selected sharded stage (the cluster primitive).
    pub shard: Option<ShardSpec>,
    /// Recompute the target (every stage when there is no target) even if cached.
    pub force: bool,
    /// Print what would run and why; run nothing.
    pub dry_run: bool,
}

/// What the complete shards of a stage's current key hold ([`Engine::totals`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Totals {
    pub rows: usize,
    /// Rejected items per rejection code.
    pub rejected_by_code: BTreeMap<String, usize>,
    /// (complete shards, shard count) of the layout with the most; `None`: none complete.
    pub shards: Option<(usize, u32)>,
}

impl Totals {
    /// Rejected items, every code.
    pub fn rejected(&self) -> usize {
        self.rejected_by_code.values().sum()
    }
}

/// One selected stage and the shards it lacks (empty: nothing to do).
#[derive(Debug, Clone)]
pub struct PendingStage {
    pub(crate) index: usize,
    pub name: &'static str,
    pub key: String,
    pub shard_count: u32,
    pub pending: Vec<ShardSpec>,
    /// Selected shards already complete.
    pub cached: usize,
    pub forced: bool,
}

#[derive(Debug, Clone)]
pub enum StageOutcome {
    /// Already cached; nothing done.
    Fresh,
    /// `dry_run`: would run, because of this freshness.
    WouldRun(Freshness),
    Ran {
        shards_run: usize,
        shards_cached: usize,
    },
}

#[derive(Debug, Clone)]
pub struct StageReport {
    pub name: &'static str,
    pub key: String,
    pub outcome: StageOutcome,
    /// Over every complete shard of the key (also those cached from before).
    pub rows: usize,
    pub rejected_by_code: BTreeMap<String, usize>,
}

pub struct Engine {
    registry: Registry,
    tree: ConfigTree,
    overrides: Vec<String>,
    config: EngineConfig,
    store: CacheStore,
    memo: FingerprintMemo,
    cancel: Arc<AtomicBool>,
    progress: MultiProgress,
}

impl Engine {
    /// Validates the whole config (top level and every stage section) before anything runs.
    pub fn new(registry: Registry, tree: ConfigTree, overrides: Vec<String>) -> Result<Self, EngineError> {
        let config = EngineConfig {
            cache: tree.section("cache")?,
            shards: tree.section("shards")?,
            threads: tree.section("threads")?,
            vocabulary: tree.section("vocabulary")?,
        };
        config
            .vocabulary
            .validate()
            .map_err(|message| ConfigError::Invalid { section: "vocabulary".into(), message })?;
        if config.shards == 0 {
            return Err(ConfigError::Invalid { section: "shards".into(), message: "must be at least 1".into() }.into());
        }
        for stage in &registry.stages {
            stage.params(&tree)?;
        }
        let store = CacheStore::new(&config.cache);
        let memo = FingerprintMemo::open(store.root());
        Ok(Engine {
            registry,
            tree,
            overrides,
            config,
            store,
            memo,
            cancel: Arc::new(AtomicBool::new(false)),
            progress: MultiProgress::new(),
        })
    }

    pub fn store(&self) -> &CacheStore {
        &self.store
    }
    pub fn config(&self) -> &EngineConfig {
        &self.config
    }
    pub fn tree(&self) -> &ConfigTree {
        &self.tree
    }
    /// Set it (e.g. from a Ctrl-C handler) to stop after the shards in flight.
    pub fn cancel_flag(&self) -> Arc<AtomicBool> {
        self.cancel.clone()
    }
    pub fn stage_names(&self) -> Vec<&'static str> {
        self.registry.names()
    }
    /// The upstream stages of a registered stage (empty for an unknown name).
    pub fn upstream_of(&self, name: &str) -> &'static [&'static str] {
        self.registry.index_of(name).map(|i| self.registry.stages[i].upstream()).unwrap_or(&[])
    }
    pub fn check_stage(&self, name: &str) -> Result<(), EngineError> {
        self.registry.index_of(name).map(|_| ())
    }

    fn shard_count(&self, stage: &dyn DynStage) -> u32 {
        match stage.kind() {
            StageKind::Sharded => self.config.shards,
            StageKind::Global => 1,
        }
    }

    fn run_context(&self, info: &KeyInfo) -> RunContext {
        let mut ctx = RunContext::new(self.config.vocabulary.clone());
        ctx.input_hashes = info.inputs.iter().map(|(p, h)| (p.into(), h.clone())).collect();
        ctx
    }

    /// Keys and freshness of every stage, in topological order. Runs nothing (it does hash
    /// input files it has not seen before).
    pub fn plan(&self) -> Result<Vec<StagePlan>, EngineError> {
        let mut plans: Vec<StagePlan> = Vec::new();
        for stage in &self.registry.stages {
            let name = stage.name();
            let params = stage.params(&self.tree)?;
            let bare = RunContext::new(self.config.vocabulary.clone());
            let files = stage.input_files(&self.tree, &bare).map_err(|error| EngineError::StageFailed {
                stage: name.into(),
                phase: StagePhase::ListingInputs,
                error,
            })?;
            // A declared input that does not exist (yet) keys as `missing`: planning (and
            // `dag`) still works, and the stage that reads it fails naming the file.
            let hashes: Result<Vec<(String, String)>, EngineError> = files
                .par_iter()
                .map(|f| match self.memo.sha256(f) {
                    Ok(hash) => Ok((f.display().to_string(), hash)),
                    Err(EngineError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
                        Ok((f.display().to_string(), MISSING_INPUT.to_string()))
                    }
                    Err(e) => Err(e),
                })
                .collect();
            let upstream = stage
                .upstream()
                .iter()
                .map(|up| {
                    let key = plans.iter().find(|p| p.name == *up).map(|p| p.key.clone()).unwrap_or_default();
                    (up.to_string(), key)
                })
                .collect();
            let info = KeyInfo {
                stage: name.to_string(),
                code_version: stage.code_version(),
                params: serde_json::to_value(&params).unwrap_or_default(),
                upstream,
                inputs: hashes?.into_iter().collect(),
                key_algorithm: KEY_ALGORITHM_VERSION,
            };
            let key = compute_key(&info, &params);
            let freshness = self.freshness(stage.as_ref(), &key, &info);
            plans.push(StagePlan {
                name,
                upstream: stage.upstream(),
                kind: stage.kind(),
                key,
                info,
                freshness,
                on_demand: !stage.runs_by_default(),
            });
        }
        self.memo.save()?;
        Ok(plans)
    }

    fn freshness(&self, stage: &dyn DynStage, key: &str, info: &KeyInfo) -> Freshness {
        let name = stage.name();
        let wanted = self.shard_count(stage);
        let corrupt = self.store.corrupt_shards(name, key, wanted);
        if !corrupt.is_empty() {
            return Freshness::Corrupt(
                corrupt.into_iter().map(|(shard, problem)| format!("shard {shard}: {problem}")).collect(),
            );
        }
        if self.store.complete_count(name, key, wanted).is_some() {
            return Freshness::Fresh;
        }
        let done = self.store.completed_layouts(name, key).remove(&wanted).map(|s| s.len()).unwrap_or(0);
        if done > 0 {
            return Freshness::Partial { done, total: wanted as usize };
        }
        match self
            .store
            .latest(name)
            .filter(|latest| latest != key)
            .and_then(|latest| self.store.read_key_info(name, &latest))
        {
            Some(cached) => Freshness::Stale(stale_causes(&cached, info)),
            None => Freshness::Missing,
        }
    }

    /// What `options` selects, in topological order, with the shards each stage lacks.
    /// Shared by the local executor and the cluster backends.
    pub fn pending_work(&self, options: &RunOptions) -> Result<(Vec<StagePlan>, Vec<PendingStage>), EngineError> {
        let plans = self.plan()?;
        let selected: Vec<usize> = match &options.target {
            Some(target) if options.only => vec![self.registry.index_of(target)?],
            Some(target) => self.registry.with_ancestors(target)?,
            None => (0..plans.len()).filter(|&i| self.registry.stages[i].runs_by_default()).collect(),
        };
        let mut work = Vec::new();
        for index in selected {
            let plan = &plans[index];
            let stage = self.registry.stages[index].as_ref();
            let forced = options.force && options.target.as_deref().is_none_or(|t| t == plan.name);
            let shard_selected =
                |s: &ShardSpec| options.shard.is_none_or(|want| stage.kind() == StageKind::Global || *s == want);
            let shard_count = self.shard_count(stage);
            let selected: Vec<ShardSpec> = ShardSpec::all(shard_count).filter(shard_selected).collect();
            let pending: Vec<ShardSpec> = selected
                .iter()
                .copied()
                .filter(|s| forced || !(plan.freshness.is_fresh() || self.store.is_complete(plan.name, &plan.key, *s)))
                .collect();
            if options.only || options.shard.is_some() {
                for up in plan.upstream {
                    self.check_upstream_ready(&plans, plan.name, up, &pending)?;
                }
            }
            let cached = selected.len() - pending.len();
            work.push(PendingStage {
                index,
                name: plan.name,
                key: plan.key.clone(),
                shard_count,
                pending,
                cached,
                forced,
            });
        }
        Ok((plans, work))
    }

    /// Runs what `options` selects on the local pool; returns a report per selected stage.
    pub fn run(&self, options: &RunOptions) -> Result<Vec<StageReport>, EngineError> {
        let (plans, work) = self.pending_work(options)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(self.config.threads)
            .build()
            .map_err(|e| EngineError::ThreadPool { threads: self.config.threads, message: e.to_string() })?;
        let mut reports = Vec::new();
        for stage_work in work {
            let plan = &plans[stage_work.index];
            let pending = &stage_work.pending;
            let outcome = if pending.is_empty() {
                tracing::info!(stage = plan.name, key = %plan.key, "fresh: nothing to do");
                StageOutcome::Fresh
            } else if options.dry_run {
                StageOutcome::WouldRun(if stage_work.forced { Freshness::Missing } else { plan.freshness.clone() })
            } else {
                let stage = self.registry.stages[stage_work.index].as_ref();
                pool.install(|| self.execute(stage, plan, &plans, pending, stage_work.forced))?;
                StageOutcome::Ran { shards_run: pending.len(), shards_cached: stage_work.cached }
            };
            let Totals { rows, rejected_by_code, .. } = self.totals(plan);
            reports.push(StageReport { name: plan.name, key: plan.key.clone(), outcome, rows, rejected_by_code });
        }
        Ok(reports)
    }

    fn check_upstream_ready(
        &self,
        plans: &[StagePlan],
        stage: &str,
        upstream: &str,
        pending: &[ShardSpec],
    ) -> Result<(), EngineError> {
        let up = plans.iter().find(|p| p.name == upstream).expect("registered upstream has a plan");
        let ready = up.freshness.is_fresh() || pending.iter().all(|s| self.store.is_complete(up.name, &up.key, *s));
        if ready {
            Ok(())
        } else {
            Err(EngineError::UpstreamNotCached {
                stage: stage.into(),
                upstream: upstream.into(),
                status: up.freshness.to_string(),
            })
        }
    }

    /// Rows and rejections over the complete shards of the plan's key (of the shard layout
    /// with the most complete shards): what `run`'s summary and `status` print.
    pub fn totals(&self, plan: &StagePlan) -> Totals {
        let mut totals = Totals::default();
        let layouts = self.store.completed_layouts(plan.name, &plan.key);
        let Some((&count, shards)) = layouts.iter().max_by_key(|(_, s)| s.len()) else { return totals };
        totals.shards = Some((shards.len(), count));
        for shard in shards {
            if let Some(record) = self.store.read_record(plan.name, &plan.key, *shard) {
                totals.rows += record.rows;
                for (code, n) in record.rejected_by_code {
                    *totals.rejected_by_code.entry(code).or_insert(0) += n;
                }
            }
        }
        totals
    }

    /// Paths of a stage's complete output (or rejection) tables for the current config.
    pub fn output_parts(&self, stage: &str, rejections: bool) -> Result<Vec<std::path::PathBuf>, EngineError> {
        let index = self.registry.index_of(stage)?;
        let plans = self.plan()?;
        let plan = &plans[index];
        let wanted = self.shard_count(self.registry.stages[index].as_ref());
        let Some(count) = self.store.complete_count(stage, &plan.key, wanted) else {
            return Err(EngineError::NotCached { stage: stage.into(), status: plan.freshness.to_string() });
        };
        Ok(ShardSpec::all(count)
            .map(|s| {
                if rejections {
                    self.store.layout().rejections_part(stage, &plan.key, s)
                } else {
                    self.store.layout().part(stage, &plan.key, s)
                }
            })
            .collect())
    }

    /// Every shard of the stage's complete output, in shard order.
    pub fn read_output(&self, stage: &str) -> Result<Vec<RecordBatch>, EngineError> {
        self.read_output_columns(stage, &[])
    }

    /// [`Engine::read_output`] with only `columns` decoded (empty: all).
    pub fn read_output_columns(&self, stage: &str, columns: &[&str]) -> Result<Vec<RecordBatch>, EngineError> {
        let mut batches = Vec::new();
        for part in self.output_parts(stage, false)? {
            batches.extend(crate::store::read_parquet_columns(&part, columns)?);
        }
        Ok(batches)
    }

    /// The stage's own summary of its complete output (see [`crate::Stage::summary`]).
    pub fn summary(&self, stage: &str) -> Result<Option<String>, EngineError> {
        let index = self.registry.index_of(stage)?;
        let dyn_stage = self.registry.stages[index].as_ref();
        if !dyn_stage.has_summary() {
            return Ok(None);
        }
        Ok(dyn_stage.summary(&self.tree, &self.read_output_columns(stage, dyn_stage.summary_columns())?))
    }

    /// Deletes the cache of one stage (or all).
    pub fn clean(&self, stage: Option<&str>) -> Result<Vec<std::path::PathBuf>, EngineError> {
        let names: Vec<&str> = match stage {
            Some(name) => {
                self.registry.index_of(name)?;
                vec![name]
            }
            None => self.registry.names(),
        };
        let mut removed = Vec::new();
        for name in names {
            let dir = self.store.layout().stage_dir(name);
            if dir.exists() {
                std::fs::remove_dir_all(&dir).map_err(|e| EngineError::io(&dir, e))?;
                removed.push(dir);
            }
        }
        Ok(removed)
    }
}
