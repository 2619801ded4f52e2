//! `rhpipe bench train [baseline=RHPIPE] [key=value ...]`: training speed and memory. Runs
//! `rhpipe run stage=train` with the given keys as a child process — from a fresh network in a
//! temporary `train.work_dir` (never resuming or publishing the user's run) — and prints its
//! steps per second, where a step's time goes (the `train` table's phase columns) and the
//! process's peak RSS; with `baseline=`, the same run of that binary (e.g. an older build)
//! beside it. Set the steps (`train.steps=30`); for the 203 training heads give
//! `manifest=manifests/train-fixture.yaml`.

use anyhow::Context;
use rhpipe_engine::{Engine, RunOptions};
use rhpipe_stages::train::TrainStep;
use std::path::Path;

/// One build's measured run.
struct Measured {
    label: String,
    seconds: f64,
    peak_rss_kib: i64,
    /// "N steps, final loss L, R steps/s": the run's own summary line.
    summary: String,
}

/// Runs `exe run stage=train` with `args` in the fresh work dir `work`.
fn measure(label: &str, exe: &Path, args: &[String], work: &Path) -> anyhow::Result<Measured> {
    let mut words: Vec<String> = vec!["run".into(), "stage=train".into(), "only=true".into(), "force=true".into()];
    words.extend(args.iter().filter(|a| !a.starts_with("baseline=")).cloned());
    words.push(format!("train.work_dir={}", work.display()));
    words.push("train.publish=null".into());
    let words: Vec<&str> = words.iter().map(String::as_str).collect();
    let (seconds, peak_rss_kib, stdout) = crate::child::measured(exe, &words)?;
    let summary = stdout
        .lines()
        .find(|l| l.contains(" steps, final loss "))
        .with_context(|| format!("{}: no training summary in its output:\n{stdout}", exe.display()))?
        .to_string();
    Ok(Measured { label: label.to_string(), seconds, peak_rss_kib, summary })
}

pub fn bench_train(engine: &Engine, options: &crate::DagBenchOptions) -> anyhow::Result<()> {
    // The upstream tables first, so that the runs below time training only.
    engine.run(&RunOptions { target: Some("voxelize".into()), ..Default::default() })?;
    let config: rhpipe_reghead::TrainConfig = engine.tree().section("train")?;
    let this = std::env::current_exe()?;
    let work = tempfile::tempdir()?;
    let mut runs = vec![measure("this build", &this, &options.args, &work.path().join("this"))?];
    if let Some(baseline) = &options.baseline {
        runs.push(measure(
            &format!("baseline {}", baseline.display()),
            baseline,
            &options.args,
            &work.path().join("base"),
        )?);
    }
    // This build's table, read with the keys its run had.
    let keys = [format!("train.work_dir={}", work.path().join("this").display()), "train.publish=null".into()];
    let table = crate::engine_with(engine, &keys)?.read_output("train")?;
    let steps = TrainStep::read(&table)?;
    println!(
        "train benchmark: {} steps, K = {}, N = {}, {} targets x {} views of {}², {} target points, {} rayon threads",
        steps.len(),
        config.anchors,
        config.queries,
        config.targets_per_step,
        config.views,
        config.image_size,
        config.target_points,
        crate::rayon_threads()
    );
    println!("{:<48} {:>9} {:>13}  summary", "build", "wall s", "peak RSS MB");
    for run in &runs {
        println!("{:<48} {:>9.1} {:>13.0}  {}", run.label, run.seconds, run.peak_rss_kib as f64 / 1024.0, run.summary);
    }
    // The first step pays one-off costs (allocator, libtorch's kernels): left out of the means.
    let timed = if steps.len() > 1 { &steps[1..] } else { &steps[..] };
    let mean = |f: fn(&TrainStep) -> f64| timed.iter().map(f).sum::<f64>() / timed.len().max(1) as f64;
    println!("this build, mean per step (steps 2..{}):", steps.len());
    println!("{:<12} {:>9}", "phase", "seconds");
    for (phase, seconds) in [
        ("prepare", mean(|s| s.prepare_seconds)),
        ("forward", mean(|s| s.forward_seconds)),
        ("splats", mean(|s| s.splat_seconds)),
        ("backward", mean(|s| s.backward_seconds)),
        ("optimiser", mean(|s| s.optimiser_seconds)),
        ("step", mean(|s| s.seconds)),
    ] {
        println!("{phase:<12} {seconds:>9.4}");
    }
    println!("steps/s     {:>9.3}", 1.0 / mean(|s| s.seconds).max(1e-12));
    Ok(())
}
