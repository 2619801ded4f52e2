//! `rhpipe`: the command line. Arguments are Hydra-style `key=value` words; a few keys
//! steer the command (`manifest`, `stage`, `only`, `shard`, `force`, `dry_run`, `strict`,
//! `limit`, `table`), every other one overrides the config.

mod args;
mod commands;

use args::{Backend, CommandArgs};
use clap::{Parser, Subcommand};
use commands::{blendshapes, fixture, inspect, retarget, run, slurm, sweep, view};
use rhpipe_engine::{ConfigError, ConfigTree, Engine, EngineError};
use rhpipe_slurm::SlurmProfile;
use std::io::IsTerminal;
use std::process::ExitCode;

/// The manifest used when the command line names none (the fixture DAG).
const DEFAULT_MANIFEST: &str = "manifests/fixture.yaml";

/// Exit codes (documented in the README, "Command line").
pub(crate) const EXIT_FAILURE: u8 = 1;
const EXIT_USAGE: u8 = 2;
pub(crate) const EXIT_REJECTED_STRICT: u8 = 3;
pub(crate) const EXIT_INTERRUPTED: u8 = 130;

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
    /// Benchmarks that print a table: `rhpipe bench ingest|render|import|voxelize|fixture|release|retarget|register|evaluate|view|train|loss [...]`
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
        Command::Run { .. } if parsed.control.backend == Backend::Slurm => {
            slurm::run_slurm(&engine, &parsed.control, raw)
        }
        Command::Run { .. } => run(&engine, &parsed.control, name, raw),
        Command::Dag { .. } => inspect::dag(&engine).map(|_| ExitCode::SUCCESS),
        Command::Status { .. } => inspect::status(&engine).map(|_| ExitCode::SUCCESS),
        Command::Cancel { .. } => slurm::cancel(&engine).map(|_| ExitCode::SUCCESS),
        Command::Fixture { .. } => fixture(&engine, true).map(|_| ExitCode::SUCCESS),
        Command::Show { .. } => inspect::show(&engine, &parsed.control).map(|_| ExitCode::SUCCESS),
        Command::Clean { .. } => inspect::clean(&engine, &parsed.control).map(|_| ExitCode::SUCCESS),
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
                let options = rhpipe_bench::DagBenchOptions {
                    lpips: parsed.control.lpips.clone(),
                    python: parsed.control.python.clone(),
                    baseline: parsed.control.baseline.clone(),
                    args: raw.clone(),
                };
                rhpipe_bench::run_on_dag(&what, &engine, &options)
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
