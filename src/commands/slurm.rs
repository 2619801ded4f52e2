//! `backend=slurm` runs and `rhpipe cancel` (crate `pipeline/slurm/` does the work).

use crate::args::Control;
use rhpipe_engine::{Engine, RunOptions};
use rhpipe_slurm::{ShardState, SlurmProfile};
use std::io::IsTerminal;
use std::process::ExitCode;

pub fn slurm_profile(engine: &Engine) -> anyhow::Result<SlurmProfile> {
    Ok(engine.tree().section::<Option<SlurmProfile>>("slurm")?.unwrap_or_default())
}

/// Per stage: done / queued / running / failed shards, then each failure with its log.
pub fn print_slurm_states(stages: &[rhpipe_slurm::StageState]) -> usize {
    let mut failed = 0;
    for stage in stages {
        println!(
            "  {:<10} job {:<8} {} done, {} queued, {} running, {} failed",
            stage.stage,
            stage.job_id,
            stage.count(|s| *s == ShardState::Done),
            stage.count(|s| matches!(s, ShardState::Queued(_))),
            stage.count(|s| *s == ShardState::Running),
            stage.count(|s| matches!(s, ShardState::Failed { .. })),
        );
        for (shard, state) in &stage.shards {
            if let ShardState::Failed { state, reason, log } = state {
                failed += 1;
                println!("    shard {shard} {state} ({reason}); log: {}", log.display());
            }
        }
    }
    failed
}

pub fn run_slurm(engine: &Engine, control: &Control, raw: &[String]) -> anyhow::Result<ExitCode> {
    super::fixture(engine, false)?;
    if !rhpipe_slurm::commands::available() {
        anyhow::bail!("backend=slurm: `sbatch` is not on PATH (is this a Slurm login node?)");
    }
    let profile = slurm_profile(engine)?;
    let options = RunOptions {
        target: control.stage.clone(),
        only: control.only,
        shard: None,
        force: control.force,
        dry_run: false,
    };
    let Some(record) = rhpipe_slurm::submit(engine, &options, &profile)? else {
        println!("every selected stage is fresh: nothing submitted");
        return Ok(ExitCode::SUCCESS);
    };
    for stage in &record.stages {
        let after =
            if stage.depends_on.is_empty() { String::new() } else { format!(" after {}", stage.depends_on.join(",")) };
        println!("submitted {:<10} job {} ({} shard(s){after})", stage.stage, stage.job_id, stage.shards.len());
    }
    println!("run folder: {}", record.folder.display());
    if !control.wait.unwrap_or_else(|| std::io::stdout().is_terminal()) {
        println!("not waiting; follow with `rhpipe status`, stop with `rhpipe cancel`");
        return Ok(ExitCode::SUCCESS);
    }
    let stages = rhpipe_slurm::wait_for(&record, &profile)?;
    let failed = print_slurm_states(&stages);
    if failed > 0 {
        eprintln!("error: {failed} shard(s) did not complete");
        eprintln!("hint: fix the cause, then resubmit the missing shards: rhpipe run {}", raw.join(" "));
        return Ok(ExitCode::from(crate::EXIT_FAILURE));
    }
    Ok(ExitCode::SUCCESS)
}

pub fn cancel(engine: &Engine) -> anyhow::Result<()> {
    let profile = slurm_profile(engine)?;
    let ids = rhpipe_slurm::cancel_latest(&profile.run_dir)?;
    if ids.is_empty() {
        println!("no Slurm run to cancel");
    } else {
        println!("cancelled jobs {}", ids.join(" "));
    }
    Ok(())
}
