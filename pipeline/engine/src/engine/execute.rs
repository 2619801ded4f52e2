//! Executing a planned stage: its shards on the rayon pool (each read from its upstream,
//! run, checked against the schema, written atomically with its completion record), the
//! progress bars, cancellation.

use super::*;

impl Engine {
    pub(super) fn execute(
        &self,
        stage: &dyn DynStage,
        plan: &StagePlan,
        plans: &[StagePlan],
        pending: &[ShardSpec],
        forced: bool,
    ) -> Result<(), EngineError> {
        let name = plan.name;
        self.store.write_key_info(&plan.key, &plan.info)?;

        write_atomic(&self.store.layout().config(name, &plan.key), self.tree.to_yaml().as_bytes())?;
        write_atomic(
            &self.store.layout().overrides(name, &plan.key),
            serde_yaml::to_string(&self.overrides).unwrap_or_default().as_bytes(),
        )?;

        let ctx = self.run_context(&plan.info);
        let discovery = stage.discover(&self.tree, &ctx).map_err(|error| EngineError::StageFailed {
            stage: name.into(),
            phase: StagePhase::DiscoveringItems,
            error,
        })?;
        let schema = stage.output_schema();
        let bar = self.progress.add(ProgressBar::new(0));
        bar.set_style(
            ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} identities {per_sec} ETA {eta} {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_prefix(name);
        tracing::info!(stage = name, key = %plan.key, shards = pending.len(), "running");

        let job = ShardJob {
            stage,
            plan,
            plans,
            ctx: &ctx,
            discovery: discovery.as_ref(),
            schema: &schema,
            bar: &bar,
            forced,
        };
        let failures: Vec<EngineError> = pending
            .par_iter()
            .filter_map(|&shard| {
                if self.cancel.load(Ordering::SeqCst) {
                    return None;
                }
                self.run_one_shard(&job, shard).err()
            })
            .collect();
        bar.finish_and_clear();
        if let Some(first) = failures.into_iter().next() {
            return Err(first);
        }
        // Before honouring an interruption: a stage whose last shards finished while Ctrl-C
        // was pressed is complete, and `dag` needs its LATEST to explain later keys.
        if self.store.complete_count(name, &plan.key, self.shard_count(stage)).is_some() {
            self.store.set_latest(name, &plan.key)?;
        }
        if self.cancel.load(Ordering::SeqCst) {
            return Err(EngineError::Interrupted);
        }
        Ok(())
    }

    fn run_one_shard(&self, job: &ShardJob, shard: ShardSpec) -> Result<(), EngineError> {
        let ShardJob { stage, plan, plans, ctx, discovery, schema, bar, forced } = *job;
        let started = Instant::now();
        let name = plan.name;
        let failed = |error: StageError| EngineError::StageFailed {
            stage: name.into(),
            phase: StagePhase::Shard(shard.to_string()),
            error,
        };
        let _lock = self.store.lock_shard(name, &plan.key, shard)?;
        if !forced && self.store.is_complete(name, &plan.key, shard) {
            tracing::info!(stage = name, shard = %shard, "computed meanwhile by another rhpipe process: kept");
            return Ok(());
        }
        self.store.discard_incomplete(name, &plan.key, shard)?;

        let (mut upstream, mut streamed) = (BTreeMap::new(), BTreeMap::new());
        for up in plan.upstream {
            let up_plan = plans.iter().find(|p| p.name == *up).expect("upstream planned");
            let read =
                self.read_upstream_for(name, up_plan, shard, stage.upstream_columns(up), &stage.upstream_streamed(up))?;
            upstream.insert(up.to_string(), read.batches);
            streamed
                .extend(read.streamed.into_iter().map(|column| ((up.to_string(), column.name().to_string()), column)));
        }
        let (items, mut rejections) = match discovery {
            Some(found) => (
                found.items.iter().filter(|i| shard.contains(&i.identity)).cloned().collect::<Vec<_>>(),
                found.rejections.iter().filter(|r| shard.contains(&r.identity)).cloned().collect::<Vec<_>>(),
            ),
            None => {
                let first =
                    plan.upstream.first().map(|u| upstream.get(*u).map(Vec::as_slice).unwrap_or(&[])).unwrap_or(&[]);
                (items_of(first, &ctx.vocabulary), Vec::new())
            }
        };
        let mut items = items;
        items.sort();
        bar.inc_length(items.len() as u64);

        let shard_ctx = ShardContext { run: ctx, shard, upstream, streamed, progress: bar };
        let output = stage.run_shard(&self.tree, &shard_ctx, &items).map_err(failed)?;
        check_schema(schema, &output.table)
            .map_err(|message| EngineError::SchemaMismatch { stage: name.into(), message })?;
        rejections.extend(output.rejections);
        rejections.sort();
        rejections.dedup();
        let table = drop_rejected_rows(&output.table, &rejections).map_err(|e| failed(e.into()))?;
        let rejected = rejections_table(name, &rejections).map_err(|e| failed(e.into()))?;

        let record = CompletionRecord {
            format: crate::store::FORMAT_VERSION,
            stage: name.to_string(),
            key: plan.key.clone(),
            shard: shard.to_string(),
            config: plan.info.params.clone(),
            upstream: plan.info.upstream.clone(),
            input_files: plan.info.inputs.len(),
            inputs_digest: crate::cache_key::cache_digest(&plan.info.inputs.iter().collect::<Vec<_>>()),
            rows: table.num_rows(),
            rejected: rejections.len(),
            rejected_by_code: summarize(&rejections),
            wall_time_s: started.elapsed().as_secs_f64(),
            rhpipe_version: env!("CARGO_PKG_VERSION").to_string(),
            table: Default::default(),
            rejections_table: Default::default(),
        };
        let record = self.store.write_shard(name, &plan.key, shard, &table, &rejected, record)?;
        bar.set_message(format!("shard {shard} done"));
        tracing::info!(stage = name, shard = %shard, rows = record.rows, rejected = record.rejected, seconds = format!("{:.2}", record.wall_time_s), "shard done");
        Ok(())
    }

    /// The upstream rows of the identities in `shard` (all rows for a global shard).
    /// `columns` (empty: all) decoded, the `streamed` ones left to be read value by value.
    fn read_upstream_for(
        &self,
        stage: &str,
        up: &StagePlan,
        shard: ShardSpec,
        columns: &[&str],
        streamed: &[&str],
    ) -> Result<UpstreamRead, EngineError> {
        let read = |shards: &[ShardSpec]| {
            if streamed.is_empty() {
                self.store
                    .read_parts(up.name, &up.key, shards, false, columns)
                    .map(|batches| UpstreamRead { batches, streamed: Vec::new() })
            } else {
                crate::streamed::read(&self.store.checked_parts(up.name, &up.key, shards, false)?, columns, streamed)
            }
        };
        // Same shard count: shard i needs exactly upstream part i (same partition rule).
        if shard.count > 1 && self.store.is_complete(up.name, &up.key, shard) {
            return read(&[shard]);
        }
        let count =
            self.store.complete_count(up.name, &up.key, shard.count).ok_or_else(|| EngineError::UpstreamNotCached {
                stage: stage.into(),
                upstream: up.name.into(),
                status: up.freshness.to_string(),
            })?;
        let all: Vec<ShardSpec> = ShardSpec::all(count).collect();
        let read = read(&all)?;
        if shard.count == 1 {
            return Ok(read);
        }
        read.filter(|b| shard_mask(b, shard)).map_err(|e| EngineError::StageFailed {
            stage: stage.into(),
            phase: StagePhase::Shard(shard.to_string()),
            error: Box::new(e),
        })
    }
}

/// What every shard of one stage's run shares.
#[derive(Clone, Copy)]
struct ShardJob<'a> {
    stage: &'a dyn DynStage,
    plan: &'a StagePlan,
    plans: &'a [StagePlan],
    ctx: &'a RunContext,
    discovery: Option<&'a crate::stage::Discovery>,
    schema: &'a arrow::datatypes::SchemaRef,
    bar: &'a ProgressBar,
    /// `force=true`: recompute even a shard another process completed meanwhile.
    forced: bool,
}

fn string_column<'a>(batch: &'a RecordBatch, name: &str) -> Option<&'a StringArray> {
    batch.column_by_name(name)?.as_any().downcast_ref::<StringArray>()
}

/// The rows of `batch` whose identity is in `shard` (`None`: no identity column, all).
fn shard_mask(batch: &RecordBatch, shard: ShardSpec) -> Option<arrow::array::BooleanArray> {
    let ids = string_column(batch, IDENTITY_COLUMN)?;
    Some((0..ids.len()).map(|i| Some(shard.contains(ids.value(i)))).collect())
}

/// The items (identity with its expressions, in vocabulary order) present in `batches`.
fn items_of(batches: &[RecordBatch], vocabulary: &crate::context::Vocabulary) -> Vec<Item> {
    let mut by_identity: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for batch in batches {
        let Some(ids) = string_column(batch, IDENTITY_COLUMN) else { continue };
        let exprs = string_column(batch, EXPRESSION_COLUMN);
        for row in 0..batch.num_rows() {
            let entry = by_identity.entry(ids.value(row).to_string()).or_default();
            if let Some(e) = exprs.filter(|e| e.is_valid(row)) {
                let expression = e.value(row).to_string();
                if !entry.contains(&expression) {
                    entry.push(expression);
                }
            }
        }
    }
    by_identity
        .into_iter()
        .map(|(identity, mut expressions)| {
            expressions.sort_by_key(|e| vocabulary.position(e));
            Item { identity, expressions }
        })
        .collect()
}
