//! Submitting a run, waiting for it, and reading its state back.
//!
//! A run folder (`<slurm.run_dir>/<run id>/`) holds `config.yaml` (the resolved config,
//! written once; tasks read it by path and never re-resolve overrides), one `<stage>.sbatch`
//! script per submitted stage, `jobs.json` (job ids, shard lists, keys) and
//! `logs/<stage>-<shard>.log`. `<slurm.run_dir>/LATEST` names the newest run, for
//! `rhpipe status` and `rhpipe cancel`.

use crate::commands::{self, TaskState};
use crate::profile::SlurmProfile;
use crate::SlurmError;
use indicatif::{ProgressBar, ProgressStyle};
use rhpipe_engine::store::write_atomic;
use rhpipe_engine::{ConfigTree, Engine, RunOptions, ShardSpec};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunRecord {
    pub run_id: String,
    pub folder: PathBuf,
    pub cache: PathBuf,
    pub stages: Vec<SubmittedStage>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SubmittedStage {
    pub stage: String,
    pub key: String,
    pub job_id: String,
    pub shard_count: u32,
    pub shards: Vec<u32>,
    pub depends_on: Vec<String>,
}

impl SubmittedStage {
    pub fn log_path(&self, folder: &Path, shard: u32) -> PathBuf {
        folder.join("logs").join(format!("{}-{shard}.log", self.stage))
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum ShardState {
    Done,
    Queued(String),
    Running,
    /// The task left the queue without a completion record: Slurm's state and reason
    /// (when it still remembers them) and the task's log.
    Failed {
        state: String,
        reason: String,
        log: PathBuf,
    },
}

#[derive(Debug, Clone)]
pub struct StageState {
    pub stage: String,
    pub job_id: String,
    pub shards: Vec<(ShardSpec, ShardState)>,
}

impl StageState {
    pub fn count(&self, want: fn(&ShardState) -> bool) -> usize {
        self.shards.iter().filter(|(_, s)| want(s)).count()
    }
}

fn folder_error(path: &Path, message: impl ToString) -> SlurmError {
    SlurmError::RunFolder { path: path.to_path_buf(), message: message.to_string() }
}

fn absolute(path: &Path) -> PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf())
}

/// Submits every selected stage that lacks shards. Returns `None` when all is fresh.
pub fn submit(engine: &Engine, options: &RunOptions, profile: &SlurmProfile) -> Result<Option<RunRecord>, SlurmError> {
    let (_, work) = engine.pending_work(options)?;
    if work.iter().all(|w| w.pending.is_empty()) {
        return Ok(None);
    }
    let run_dir = absolute(&profile.run_dir);
    let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let run_id = format!("run-{stamp}-{}", std::process::id());
    let folder = run_dir.join(&run_id);
    std::fs::create_dir_all(folder.join("logs")).map_err(|e| folder_error(&folder, e))?;

    // The resolved config, with the cache made absolute so tasks find it from any node.
    let cache = absolute(&engine.config().cache);
    let mut tree: ConfigTree = engine.tree().clone();
    tree.apply(&rhpipe_engine::overrides::Override {
        op: rhpipe_engine::overrides::OverrideOp::Set,
        path: vec!["cache".into()],
        value: Some(serde_yaml::Value::String(cache.display().to_string())),
        text: String::new(),
    })
    .map_err(rhpipe_engine::EngineError::from)?;
    let config_path = folder.join("config.yaml");
    write_atomic(&config_path, tree.to_yaml().as_bytes())?;

    let rhpipe = match &profile.rhpipe {
        Some(path) => absolute(path),
        None => std::env::current_exe()
            .map_err(|e| folder_error(&folder, format!("cannot locate the rhpipe binary: {e}")))?,
    };
    let workdir = std::env::current_dir().map_err(|e| folder_error(&folder, e))?;
    let mut stages: Vec<SubmittedStage> = Vec::new();
    for stage_work in work.iter().filter(|w| !w.pending.is_empty()) {
        let upstream = engine.upstream_of(stage_work.name);
        let depends_on: Vec<String> =
            stages.iter().filter(|s| upstream.contains(&s.stage.as_str())).map(|s| s.job_id.clone()).collect();
        let shards: Vec<u32> = stage_work.pending.iter().map(|s| s.index).collect();
        let resources = profile.resources(stage_work.name);
        let script = folder.join(format!("{}.sbatch", stage_work.name));
        let force = if options.force && stage_work.forced { " force=true" } else { "" };
        let body = format!(
            "#!/bin/bash\n# rhpipe {run_id}: stage {stage}, shard $SLURM_ARRAY_TASK_ID of {n}\nset -euo pipefail\ncd {workdir}\nexport RAYON_NUM_THREADS=\"${{SLURM_CPUS_PER_TASK:-1}}\"\nexec {rhpipe} run config={config} only=true stage={stage} shard=\"$SLURM_ARRAY_TASK_ID/{n}\"{force}\n",
            stage = stage_work.name,
            n = stage_work.shard_count,
            workdir = shell_quote(&workdir.display().to_string()),
            rhpipe = shell_quote(&rhpipe.display().to_string()),
            config = shell_quote(&config_path.display().to_string()),
        );
        write_atomic(&script, body.as_bytes())?;
        let mut array = commands::array_spec(&shards);
        if let Some(p) = resources.max_parallel.filter(|p| *p > 0) {
            array.push_str(&format!("%{p}"));
        }
        let mut args = vec![
            format!("--job-name=rhpipe-{}", stage_work.name),
            format!("--array={array}"),
            format!("--output={}", folder.join("logs").join(format!("{}-%a.log", stage_work.name)).display()),
            "--kill-on-invalid-dep=yes".to_string(),
        ];
        if !depends_on.is_empty() {
            args.push(format!("--dependency=afterok:{}", depends_on.join(":")));
        }
        args.extend(resources.sbatch_args());
        args.push(script.display().to_string());
        let job_id = commands::sbatch(&args, profile.submit_tries)?;
        tracing::info!(stage = stage_work.name, job = %job_id, shards = %commands::array_spec(&shards), "submitted");
        stages.push(SubmittedStage {
            stage: stage_work.name.to_string(),
            key: stage_work.key.clone(),
            job_id,
            shard_count: stage_work.shard_count,
            shards,
            depends_on,
        });
        // Saved after every submission, so a crash mid-way still leaves the ids to cancel.
        let record =
            RunRecord { run_id: run_id.clone(), folder: folder.clone(), cache: cache.clone(), stages: stages.clone() };
        save_record(&run_dir, &record)?;
    }
    Ok(Some(RunRecord { run_id, folder, cache, stages }))
}

fn shell_quote(text: &str) -> String {
    format!("'{}'", text.replace('\'', "'\\''"))
}

fn save_record(run_dir: &Path, record: &RunRecord) -> Result<(), SlurmError> {
    let json = serde_json::to_vec_pretty(record).unwrap_or_default();
    write_atomic(&record.folder.join("jobs.json"), &json)?;
    write_atomic(&run_dir.join("LATEST"), format!("{}\n", record.run_id).as_bytes())?;
    Ok(())
}

fn load_latest(run_dir: &Path) -> Result<Option<RunRecord>, SlurmError> {
    let run_dir = absolute(run_dir);
    let Ok(latest) = std::fs::read_to_string(run_dir.join("LATEST")) else { return Ok(None) };
    let path = run_dir.join(latest.trim()).join("jobs.json");
    let bytes = std::fs::read(&path).map_err(|e| folder_error(&path, e))?;
    serde_json::from_slice(&bytes).map(Some).map_err(|e| folder_error(&path, e))
}

/// Each submitted shard's state: the completion record first, then Slurm.
pub fn states(record: &RunRecord, queued: &BTreeMap<(String, u32), TaskState>) -> Vec<StageState> {
    let store = rhpipe_engine::store::CacheStore::new(&record.cache);
    record
        .stages
        .iter()
        .map(|stage| {
            let mut remembered: Option<BTreeMap<u32, TaskState>> = None;
            let shards = stage
                .shards
                .iter()
                .map(|&index| {
                    let spec = ShardSpec { index, count: stage.shard_count };
                    let state = if store.is_complete(&stage.stage, &stage.key, spec) {
                        ShardState::Done
                    } else if let Some(task) = queued.get(&(stage.job_id.clone(), index)) {
                        match task.state.as_str() {
                            "RUNNING" | "COMPLETING" | "CONFIGURING" => ShardState::Running,
                            _ => ShardState::Queued(task.reason.clone()),
                        }
                    } else {
                        let known = remembered.get_or_insert_with(|| commands::scontrol_show_job(&stage.job_id));
                        let task = known.get(&index).cloned().unwrap_or(TaskState {
                            state: "UNKNOWN".into(),
                            reason: "no longer known to Slurm".into(),
                        });
                        ShardState::Failed {
                            state: task.state,
                            reason: task.reason,
                            log: stage.log_path(&record.folder, index),
                        }
                    };
                    (spec, state)
                })
                .collect();
            StageState { stage: stage.stage.clone(), job_id: stage.job_id.clone(), shards }
        })
        .collect()
}

/// Polls `squeue` (one call per interval for all jobs) until none of the run's tasks is
/// queued or running; a progress bar counts completion records.
pub fn wait_for(record: &RunRecord, profile: &SlurmProfile) -> Result<Vec<StageState>, SlurmError> {
    let ids: Vec<String> = record.stages.iter().map(|s| s.job_id.clone()).collect();
    let total: usize = record.stages.iter().map(|s| s.shards.len()).sum();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} shards {elapsed} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix("slurm");
    let interval = Duration::from_secs_f64(profile.poll_interval_s.max(0.2));
    let mut last_done = usize::MAX;
    loop {
        let queued = commands::squeue(&ids)?;
        let done = states(record, &queued).iter().map(|s| s.count(|x| *x == ShardState::Done)).sum::<usize>();
        bar.set_position(done as u64);
        bar.set_message(format!("{} queued or running", queued.len()));
        if done != last_done {
            tracing::info!(done, total, queued = queued.len(), "slurm progress");
            last_done = done;
        }
        if queued.is_empty() {
            break;
        }
        std::thread::sleep(interval);
    }
    bar.finish_and_clear();
    Ok(states(record, &BTreeMap::new()))
}

/// The state of the newest run in `run_dir`, if there is one.
pub fn latest_status(run_dir: &Path) -> Result<Option<(RunRecord, Vec<StageState>)>, SlurmError> {
    let Some(record) = load_latest(run_dir)? else { return Ok(None) };
    let ids: Vec<String> = record.stages.iter().map(|s| s.job_id.clone()).collect();
    let queued = if commands::available() { commands::squeue(&ids)? } else { BTreeMap::new() };
    let states = states(&record, &queued);
    Ok(Some((record, states)))
}

/// Cancels every job of the newest run; returns the ids.
pub fn cancel_latest(run_dir: &Path) -> Result<Vec<String>, SlurmError> {
    let Some(record) = load_latest(run_dir)? else { return Ok(Vec::new()) };
    let ids: Vec<String> = record.stages.iter().map(|s| s.job_id.clone()).collect();
    commands::scancel(&ids)?;
    Ok(ids)
}
