//! `rhpipe bench ...`: every benchmark of the project, each printing a table beside the
//! Python tool people use instead (the references are the `*.py` files beside this crate,
//! `bench/`). Timings belong here and in BENCHMARKS.md, never in tests.
//!
//! Standalone benchmarks build their own inputs ([`run`]); `register`, `evaluate`, `view`,
//! `train` and `loss` (the training loss of each method's registrations: a measure, not a
//! timing) run the configured DAG first and take the run's keys ([`run_on_dag`]).

mod child;
mod evaluate;
mod fixture;
mod ingest;
mod loss;
mod register;
mod release;
mod render;
mod retarget;
mod train;
mod view;

use anyhow::bail;
use rhpipe_engine::Engine;
use std::path::PathBuf;

/// The benchmarks that take the run's config (the DAG's keys) rather than their own arguments.
pub const ON_DAG: [&str; 5] = ["register", "evaluate", "view", "train", "loss"];

/// A standalone benchmark: `ingest`, `render`, `import`, `voxelize`, `fixture`, `release`, `retarget`.
pub fn run(what: &str, args: &[String]) -> anyhow::Result<()> {
    match what {
        "ingest" => ingest::bench_ingest(args),
        "render" => render::bench_render(args),
        "import" => render::bench_import(args),
        "voxelize" => render::bench_voxelize(args),
        "fixture" => fixture::bench_fixture(args),
        "release" => release::bench_release(args),
        "retarget" => retarget::bench_retarget(args),
        other => bail!(
            "unknown benchmark `{other}`; benchmarks: ingest, render, import, voxelize, fixture, release, retarget, {}",
            ON_DAG.join(", ")
        ),
    }
}

/// What the benchmarks on the DAG take besides the engine.
#[derive(Debug, Clone, Default)]
pub struct DagBenchOptions {
    /// `evaluate`'s LPIPS weights and Python reference interpreter.
    pub lpips: Option<PathBuf>,
    pub python: Option<PathBuf>,
    /// `train`: another rhpipe binary run beside this one.
    pub baseline: Option<PathBuf>,
    /// The command line's arguments after the benchmark's name (`train` passes them on to
    /// the runs it measures).
    pub args: Vec<String>,
}

/// A benchmark of [`ON_DAG`] on the engine's DAG (whose fixture the caller has prepared).
pub fn run_on_dag(what: &str, engine: &Engine, options: &DagBenchOptions) -> anyhow::Result<()> {
    match what {
        "register" => register::bench_register(engine),
        "evaluate" => evaluate::bench_evaluate(engine, options.lpips.clone(), options.python.clone()),
        "train" => train::bench_train(engine, options),
        "view" => view::bench_view(engine),
        "loss" => loss::bench_loss(engine),
        other => bail!("`{other}` is not a benchmark on the DAG ({})", ON_DAG.join(", ")),
    }
}

/// The engine's config with `keys` (`key=value`, the override grammar) applied on top: a
/// benchmark runs a stage through the engine under the settings it measures, in the same
/// cache (other keys, other cache entries: the user's outputs stay).
fn engine_with(engine: &Engine, keys: &[String]) -> anyhow::Result<Engine> {
    let mut tree = engine.tree().clone();
    for key in keys {
        tree.apply(&rhpipe_engine::overrides::parse_override(key)?)?;
    }
    Ok(Engine::new(rhpipe_stages::registry(), tree, keys.to_vec())?)
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
