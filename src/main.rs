//! `rhpipe`: the command line. Arguments are Hydra-style `key=value` words; a few keys
//! steer the command (`manifest`, `stage`, `only`, `shard`, `force`, `dry_run`, `strict`,
//! `limit`, `table`), every other one overrides the config.

mod args;
mod blendshapes;
mod retarget;
mod sweep;
mod view;

use anyhow::Context;
use args::{Backend, CommandArgs, Control};
use clap::{Parser, Subcommand};
use rhpipe_engine::{ConfigError, ConfigTree, Engine, EngineError, Freshness, RunOptions, StageOutcome};
use rhpipe_slurm::{ShardState, SlurmProfile};
use std::io::IsTerminal;
use std::process::ExitCode;

/// The manifest used when the command line names none (the fixture DAG).
const DEFAULT_MANIFEST: &str = "manifests/fixture.yaml";

/// Exit codes (documented in the README, "Command line").
const EXIT_FAILURE: u8 = 1;
const EXIT_USAGE: u8 = 2;
const EXIT_REJECTED_STRICT: u8 = 3;
const EXIT_INTERRUPTED: u8 = 130;

#[derive(Parser)]
#[command(name = "rhpipe", version, about = "RegHead blendshape dataset pipeline", disable_help_subcommand = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run stages: `rhpipe run [manifest=PATH] [stage=NAME] [only=true] [shard=I/N] [force=true] [dry_run=true] [strict=true] [key=value ...]`; `rhpipe run -m key=a,b ...` sweeps
    Run {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Stages, edges and freshness (fresh / partial / stale with the cause / missing)
    Dag { args: Vec<String> },
    /// Per stage: shards done, rows, rejections
    Status { args: Vec<String> },
    /// Print a stage's output table: `rhpipe show stage=NAME [limit=N] [table=rejections]`
    Show { args: Vec<String> },
    /// Delete cached outputs: `rhpipe clean [stage=NAME]`
    Clean { args: Vec<String> },
    /// Cancel the jobs of the newest Slurm run
    Cancel { args: Vec<String> },
    /// Benchmarks that print a table: `rhpipe bench ingest|render|import|voxelize|fixture|release|retarget|register|evaluate|view [...]`
    Bench { what: String, args: Vec<String> },
    /// One GLB per identity with every expression as a morph target: `rhpipe export stage=register method=NAME out=DIR`
    Export { args: Vec<String> },
    /// Render an identity's blended mesh to a PNG: `rhpipe blend identity=ID weights=frown:0.7,close_m_close_e:1 [method=optim] [out=FILE.png]`
    Blend { args: Vec<String> },
    /// Drive registered blendshapes with face tracking: `rhpipe retarget input=TAKE.csv|TAKE.jsonl [identity=ID|all] [method=reghead] [fps=60] [mapping=FILE] [model=FILE|none] [smoothing=SECONDS] [pose_zero=FRAME] [frames=8] [size=192] out=DIR`
    Retarget { args: Vec<String> },
    /// Train g_ψ (needs `torch`): `rhpipe retarget-train [out=FILE] [takes=A.csv,B.jsonl] [seed=7] [steps=4000] [hidden=64] [consistency_weight=1] [mapping=FILE] [rig=FILE.glb]`
    RetargetTrain { args: Vec<String> },
    /// Write the built-in synthetic take: `rhpipe retarget-take out=FILE.csv|FILE.jsonl`
    RetargetTake { args: Vec<String> },
    /// Look at the blendshapes in a browser: `rhpipe view [methods=a,b] [identities=a,b] [animations=DIR] [out=DIR] [serve=true] [port=8731] [three=DIR]`
    View { args: Vec<String> },
    /// Write the built-in fixture: `rhpipe fixture [out=DIR] [identities=N] [seed=S] [resolution=R] [image_size=P] [texture_size=T] [test_fraction=F]` (the `fixture.*` keys)
    Fixture { args: Vec<String> },
}

/// glibc hands every freed block above its mmap threshold (at most 32 MB) back to the
/// kernel, so the network's large activations and evaluate's frames were faulted in afresh
/// at each use: 17% of `reghead`'s inference time was page faults (BENCHMARKS.md). Large
/// blocks now stay in the heap for reuse; peak memory is unchanged.
fn keep_large_allocations() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

fn main() -> ExitCode {
    keep_large_allocations();
    let cli = Cli::parse();
    init_logging();
    let (name, raw) = match &cli.command {
        Command::Run { args } => ("run", args),
        Command::Dag { args } => ("dag", args),
        Command::Status { args } => ("status", args),
        Command::Show { args } => ("show", args),
        Command::Clean { args } => ("clean", args),
        Command::Cancel { args } => ("cancel", args),
        Command::Fixture { args } => ("fixture", args),
        Command::Export { args } => ("export", args),
        Command::Blend { args } => ("blend", args),
        Command::Retarget { args } => ("retarget", args),
        Command::RetargetTrain { args } => ("retarget-train", args),
        Command::RetargetTake { args } => ("retarget-take", args),
        Command::View { args } => ("view", args),
        // The registration and evaluation benchmarks run the fixture DAG first: they take
        // the run's keys.
        Command::Bench { what, args } if rhpipe_bench::ON_DAG.contains(&what.as_str()) => ("bench", args),
        Command::Bench { what, args } => {
            return match rhpipe_bench::run(what, args) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => fail(&e, EXIT_FAILURE),
            }
        }
    };
    if name == "run" && raw.iter().any(|a| a == "-m" || a == "--multirun") {
        let rest: Vec<String> = raw.iter().filter(|a| *a != "-m" && *a != "--multirun").cloned().collect();
        return sweep::sweep(&rest).unwrap_or_else(|e| fail(&e, EXIT_FAILURE));
    }
    // `rhpipe fixture out=DIR identities=N ...`: bare keys are the `fixture:` section's.
    let aliased: Vec<String>;
    let raw = if name == "fixture" {
        const FIXTURE_KEYS: [&str; 7] =
            ["out", "identities", "seed", "resolution", "image_size", "texture_size", "test_fraction"];
        aliased = raw
            .iter()
            .map(|a| match a.split_once('=') {
                Some((k, v)) if FIXTURE_KEYS.contains(&k) => format!("fixture.{k}={v}"),
                _ => a.clone(),
            })
            .collect();
        &aliased
    } else {
        raw
    };
    // A command's own keys (`retarget`'s `input=`, `view`'s `serve=`, ...) never reach the config.
    let own_keys: &[&str] = match name {
        "retarget" | "retarget-train" | "retarget-take" => &retarget::KEYS,
        "view" => &view::KEYS,
        _ => &[],
    };
    let (command_keys, rest) = args::CommandKeys::split(raw, own_keys);
    let raw = &rest;
    let parsed = match CommandArgs::parse(raw) {
        Ok(parsed) => parsed,
        Err(e) => return fail(&e, EXIT_USAGE),
    };
    let engine = match build_engine(&parsed) {
        Ok(engine) => engine,
        Err(e) => {
            report_config_error(name, raw, &e);
            return ExitCode::from(EXIT_USAGE);
        }
    };
    let result = match cli.command {
        Command::Run { .. } if parsed.control.backend == Backend::Slurm => run_slurm(&engine, &parsed.control, raw),
        Command::Run { .. } => run(&engine, &parsed.control, name, raw),
        Command::Dag { .. } => dag(&engine).map(|_| ExitCode::SUCCESS),
        Command::Status { .. } => status(&engine).map(|_| ExitCode::SUCCESS),
        Command::Cancel { .. } => cancel(&engine).map(|_| ExitCode::SUCCESS),
        Command::Fixture { .. } => fixture(&engine, true).map(|_| ExitCode::SUCCESS),
        Command::Show { .. } => show(&engine, &parsed.control).map(|_| ExitCode::SUCCESS),
        Command::Clean { .. } => clean(&engine, &parsed.control).map(|_| ExitCode::SUCCESS),
        Command::Export { .. } => blendshapes::export(&engine, &parsed.control).map(|_| ExitCode::SUCCESS),
        Command::Blend { .. } => blendshapes::blend(&engine, &parsed.control).map(|_| ExitCode::SUCCESS),
        Command::Retarget { .. } => {
            retarget::retarget(&engine, &parsed.control, &command_keys).map(|_| ExitCode::SUCCESS)
        }
        Command::RetargetTrain { .. } => {
            let command_line = std::env::args().skip(1).collect::<Vec<_>>().join(" ");
            retarget::train(&engine, &parsed.control, &command_keys, &command_line).map(|_| ExitCode::SUCCESS)
        }
        Command::RetargetTake { .. } => retarget::write_take(&parsed.control).map(|_| ExitCode::SUCCESS),
        Command::View { .. } => view::view(&engine, &parsed.control, &command_keys).map(|_| ExitCode::SUCCESS),
        Command::Bench { what, .. } => fixture(&engine, false)
            .and_then(|_| {
                rhpipe_bench::run_on_dag(&what, &engine, parsed.control.lpips.clone(), parsed.control.python.clone())
            })
            .map(|_| ExitCode::SUCCESS),
    };
    result.unwrap_or_else(|e| {
        let code = match e.downcast_ref::<EngineError>() {
            Some(EngineError::Interrupted) => EXIT_INTERRUPTED,
            Some(EngineError::UnknownStage { .. } | EngineError::BadShardSelector { .. } | EngineError::Config(_)) => {
                EXIT_USAGE
            }
            _ => EXIT_FAILURE,
        };
        fail(&e, code)
    })
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("RHPIPE_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let ansi = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .with_target(false)
        .init();
}

fn fail(error: &anyhow::Error, code: u8) -> ExitCode {
    eprintln!("error: {error:#}");
    ExitCode::from(code)
}

/// Defaults, then the manifest, then the overrides, then a validated engine.
pub(crate) fn build_engine(parsed: &CommandArgs) -> Result<Engine, EngineError> {
    let registry = rhpipe_stages::registry();
    let mut tree = match &parsed.control.config {
        Some(resolved) => ConfigTree::from_file(resolved)?,
        None => {
            let mut defaults = registry.default_config();
            if let serde_yaml::Value::Mapping(map) = &mut defaults {
                map.insert("slurm".into(), SlurmProfile::default_section(&registry.names()));
                map.insert(
                    "fixture".into(),
                    serde_yaml::to_value(rhpipe_fixture::FixtureConfig::default()).unwrap_or_default(),
                );
            }
            ConfigTree::new(defaults)
        }
    };
    let default_manifest = std::path::Path::new(DEFAULT_MANIFEST);
    let manifest = match &parsed.control.manifest {
        Some(m) => Some(m.as_path()),
        None if parsed.control.config.is_none() && default_manifest.is_file() => {
            tracing::debug!("no manifest= given: using {DEFAULT_MANIFEST}");
            Some(default_manifest)
        }
        None => None,
    };
    if let Some(manifest) = manifest {
        tree.merge_manifest_file(manifest)?;
    }
    for ov in &parsed.overrides {
        tree.apply(ov)?;
    }
    let texts = parsed.overrides.iter().map(|o| o.text.clone()).collect();
    Engine::new(registry, tree, texts)
}

/// Prints a config error and, for a misspelt key, the corrected command.
fn report_config_error(command: &str, raw: &[String], error: &EngineError) {
    eprintln!("error: {error}");
    if let EngineError::Config(ConfigError::UnknownKey { key, suggestion: Some(suggestion), origin }) = error {
        if origin == "command line" {
            let fixed: Vec<String> = raw
                .iter()
                .map(|arg| {
                    let bare = arg.trim_start_matches(['+', '~']);
                    match bare.split_once('=') {
                        Some((k, v)) if k == key => format!("{}{suggestion}={v}", &arg[..arg.len() - bare.len()]),
                        None if bare == key => format!("{}{suggestion}", &arg[..arg.len() - bare.len()]),
                        _ => arg.clone(),
                    }
                })
                .collect();
            eprintln!("hint: rhpipe {command} {}", fixed.join(" "));
        }
    }
}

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

fn dag(engine: &Engine) -> anyhow::Result<()> {
    let plans = engine.plan()?;
    println!("{:<10} {:<24} {:<34} status", "stage", "upstream", "key");
    for plan in &plans {
        let upstream = if plan.upstream.is_empty() { "-".to_string() } else { plan.upstream.join(",") };
        println!("{:<10} {:<24} {:<34} {}", plan.name, upstream, plan.key, plan.shown_freshness());
    }
    let edges: Vec<String> =
        plans.iter().flat_map(|p| p.upstream.iter().map(move |u| format!("{u} -> {}", p.name))).collect();
    if !edges.is_empty() {
        println!("edges: {}", edges.join(", "));
    }
    Ok(())
}

fn status(engine: &Engine) -> anyhow::Result<()> {
    let plans = engine.plan()?;
    let store = engine.store();
    println!("cache: {}", store.root().display());
    for plan in &plans {
        let layouts = store.completed_layouts(plan.name, &plan.key);
        let (mut rows, mut rejected) = (0, 0);
        let done = layouts.iter().max_by_key(|(_, s)| s.len());
        let shards = match done {
            Some((count, shards)) => {
                for shard in shards {
                    if let Some(record) = store.read_record(plan.name, &plan.key, *shard) {
                        rows += record.rows;
                        rejected += record.rejected;
                    }
                }
                format!("{}/{count} shards", shards.len())
            }
            None => "0 shards".to_string(),
        };
        let state = match &plan.freshness {
            Freshness::Fresh => "done".to_string(),
            _ => plan.shown_freshness(),
        };
        println!("{:<10} {:<12} {:>7} rows {:>5} rejected  {state}", plan.name, shards, rows, rejected);
    }
    let profile = slurm_profile(engine)?;
    if let Some((record, stages)) = rhpipe_slurm::latest_status(&profile.run_dir)? {
        println!("slurm run {} ({}):", record.run_id, record.folder.display());
        print_slurm_states(&stages);
    }
    Ok(())
}

fn slurm_profile(engine: &Engine) -> anyhow::Result<SlurmProfile> {
    Ok(engine.tree().section::<Option<SlurmProfile>>("slurm")?.unwrap_or_default())
}

/// Per stage: done / queued / running / failed shards, then each failure with its log.
fn print_slurm_states(stages: &[rhpipe_slurm::StageState]) -> usize {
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

fn run_slurm(engine: &Engine, control: &Control, raw: &[String]) -> anyhow::Result<ExitCode> {
    fixture(engine, false)?;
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
        return Ok(ExitCode::from(EXIT_FAILURE));
    }
    Ok(ExitCode::SUCCESS)
}

fn cancel(engine: &Engine) -> anyhow::Result<()> {
    let profile = slurm_profile(engine)?;
    let ids = rhpipe_slurm::cancel_latest(&profile.run_dir)?;
    if ids.is_empty() {
        println!("no Slurm run to cancel");
    } else {
        println!("cancelled jobs {}", ids.join(" "));
    }
    Ok(())
}

fn show(engine: &Engine, control: &Control) -> anyhow::Result<()> {
    use polars::prelude::*;
    let stage = control.stage.as_deref().context("show needs stage=NAME")?;
    engine.check_stage(stage)?;
    let rejections = match control.table.as_deref() {
        None | Some("output") => false,
        Some("rejections") => true,
        Some(other) => anyhow::bail!("table={other}: expected `output` or `rejections`"),
    };
    let parts = engine.output_parts(stage, rejections)?;
    let mut frame: Option<DataFrame> = None;
    for part in &parts {
        let file = std::fs::File::open(part).with_context(|| part.display().to_string())?;
        let df = ParquetReader::new(file).finish().map_err(|e| anyhow::anyhow!("{}: {e}", part.display()))?;
        frame = Some(match frame {
            None => df,
            Some(mut acc) => {
                acc.vstack_mut(&df)?;
                acc
            }
        });
    }
    let frame = frame.unwrap_or_default();
    let limit = control.limit.unwrap_or(20);
    // SAFETY of the environment: only affects polars' table formatting in this process.
    unsafe {
        std::env::set_var("POLARS_FMT_MAX_ROWS", limit.to_string());
        std::env::set_var("POLARS_FMT_STR_LEN", "60");
        std::env::set_var("POLARS_FMT_MAX_COLS", "64");
        std::env::set_var("POLARS_TABLE_WIDTH", "400");
    }
    println!("{}", frame.head(Some(limit)));
    println!(
        "{} rows in {} part file(s) under {}",
        frame.height(),
        parts.len(),
        parts.first().and_then(|p| p.parent()).map(|p| p.display().to_string()).unwrap_or_default()
    );
    Ok(())
}

fn clean(engine: &Engine, control: &Control) -> anyhow::Result<()> {
    let removed = engine.clean(control.stage.as_deref())?;
    if removed.is_empty() {
        println!("nothing to clean");
    }
    for dir in removed {
        println!("removed {}", dir.display());
    }
    Ok(())
}
