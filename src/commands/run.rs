//! `rhpipe run` (and the fixture it generates first): the DAG through the target stage, each
//! stage's outcome, the rejections by reason and the stages' summaries.

use crate::args::Control;
use crate::{EXIT_INTERRUPTED, EXIT_REJECTED_STRICT};
use rhpipe_engine::{Engine, EngineError, RunOptions, StageOutcome};
use std::process::ExitCode;

/// Writes the fixture of the config's `fixture:` section (always with `rhpipe fixture`; for a
/// run only when `fixture.generate=true` and it is missing or was made differently).
pub(crate) fn fixture(engine: &Engine, always: bool) -> anyhow::Result<()> {
    let config: rhpipe_fixture::FixtureConfig = engine.tree().section("fixture")?;
    if !always && !config.generate {
        return Ok(());
    }
    let vocabulary = &engine.config().vocabulary;
    let started = std::time::Instant::now();
    let generated = if always {
        rhpipe_fixture::generate(&config, &vocabulary.expressions, &vocabulary.neutral)?;
        true
    } else {
        rhpipe_fixture::ensure(&config, &vocabulary.expressions, &vocabulary.neutral)?
    };
    if generated {
        tracing::info!(out = %config.out.display(), identities = config.identities, seconds = format!("{:.1}", started.elapsed().as_secs_f64()), "fixture written");
    }
    Ok(())
}

pub(crate) fn run(engine: &Engine, control: &Control, command: &str, raw: &[String]) -> anyhow::Result<ExitCode> {
    fixture(engine, false)?;
    let cancel = engine.cancel_flag();
    let _ = ctrlc::set_handler(move || {
        if cancel.swap(true, std::sync::atomic::Ordering::SeqCst) {
            std::process::exit(i32::from(EXIT_INTERRUPTED));
        }
        eprintln!("interrupt: finishing the shards in flight (Ctrl-C again to abort now)");
    });
    let options = RunOptions {
        target: control.stage.clone(),
        only: control.only,
        shard: control.shard,
        force: control.force,
        dry_run: control.dry_run,
    };
    let reports = engine.run(&options).inspect_err(|e| {
        if e.is_transient() {
            eprintln!("hint: to resume, run the same command again: rhpipe {command} {}", raw.join(" "));
        }
    })?;
    let mut total_rejected = 0;
    if !options.dry_run {
        println!("outputs: {} (rhpipe show stage=NAME)", engine.store().layout().outputs_pattern());
    }
    for report in &reports {
        let rejected: usize = report.rejected_by_code.values().sum();
        total_rejected += rejected;
        let what = match &report.outcome {
            StageOutcome::Fresh => "fresh: nothing to do".to_string(),
            StageOutcome::WouldRun(why) => format!("would run ({why})"),
            StageOutcome::Ran { shards_run, shards_cached } => {
                format!("ran {shards_run} shard(s), {shards_cached} cached")
            }
        };
        println!(
            "{:<10} {:<40} {:>7} rows {:>5} rejected  key {}",
            report.name, what, report.rows, rejected, report.key
        );
    }
    if total_rejected > 0 {
        println!("rejections by reason:");
        for report in &reports {
            for (code, n) in &report.rejected_by_code {
                println!("  {:<10} {:<22} {n}", report.name, code);
            }
        }
        let stage = reports.iter().rev().find(|r| !r.rejected_by_code.is_empty()).map(|r| r.name).unwrap_or("ingest");
        println!("details: rhpipe show stage={stage} table=rejections{}", control.manifest_arg());
    }
    if !options.dry_run {
        for report in &reports {
            // A stage with shards still missing (a `shard=I/N` task) has nothing to sum up yet.
            match engine.summary(report.name) {
                Ok(Some(summary)) => println!("\n{}:\n{summary}", report.name),
                Ok(None) | Err(EngineError::NotCached { .. }) => {}
                Err(e) => tracing::warn!("no summary for {}: {e}", report.name),
            }
        }
    }
    if total_rejected > 0 && control.strict {
        eprintln!("error: {total_rejected} item(s) rejected and strict=true");
        return Ok(ExitCode::from(EXIT_REJECTED_STRICT));
    }
    Ok(ExitCode::SUCCESS)
}
