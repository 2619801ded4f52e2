//! `rhpipe bench register`: each anchor method's registration time, the `register` stage
//! run through the engine with that method alone.

use rhpipe_engine::{Engine, RunOptions};
use rhpipe_stages::register::{Method, RegisterConfig, Score, SCORE_COLUMNS};
use std::collections::BTreeMap;

/// `rhpipe bench register [key=value ...]`: runs the DAG up to `voxelize` (the fixture by
/// default), then the `register` stage once per anchor method of `register.methods`
/// (`optim`, `reghead`, `reghead_fit`), that method alone and without a ground truth, over
/// every identity, as `rhpipe run` would (its shards, its threads). Prints each identity's
/// time as the stage recorded it (`identity_seconds`: identities run side by side, so each
/// shares the cores) and the stage's wall time per identity, the throughput a user gets.
pub fn bench_register(engine: &Engine) -> anyhow::Result<()> {
    engine.run(&RunOptions { target: Some("voxelize".into()), ..Default::default() })?;
    let config: RegisterConfig = engine.tree().section("register")?;
    config.check_methods()?;
    let methods: Vec<&Method> = config.methods.iter().filter(|m| m.is_anchor_method()).collect();
    anyhow::ensure!(
        !methods.is_empty(),
        "register.methods names no anchor method (`optim`, `reghead`, `reghead_fit`): nothing to time"
    );
    println!(
        "register benchmark: K = {} anchors (reghead, reghead_fit: {}), N = {} queries, \
         {} target samples (reghead_fit: {}, {} local iteration(s)), {} shards, {} threads",
        config.anchors,
        config.reghead.anchors.unwrap_or(config.anchors),
        config.queries,
        config.target_samples,
        config.reghead_fit.target_samples,
        config.reghead_fit.fine_iterations,
        engine.config().shards,
        crate::rayon_threads()
    );
    println!("{:<12} {:<12} {:>8} {:>10}", "identity", "method", "targets", "seconds");
    let neutral = &engine.config().vocabulary.neutral;
    let mut totals = Vec::new();
    for method in methods {
        let keys = [
            format!("register.methods=[{}]", method.name()),
            "register.ground_truth=null".to_string(),
            "register.held_out_only=false".to_string(),
        ];
        let alone = crate::engine_with(engine, &keys)?;
        let started = std::time::Instant::now();
        alone.run(&RunOptions { target: Some("register".into()), only: true, force: true, ..Default::default() })?;
        let wall = started.elapsed().as_secs_f64();
        let table = alone.read_output_columns("register", SCORE_COLUMNS)?;
        // identity -> (targets, the identity's time); every row of an identity holds its time.
        let mut identities: BTreeMap<&str, (usize, f64)> = BTreeMap::new();
        for row in Score::read(&table)? {
            let entry = identities.entry(row.identity).or_insert((0, row.identity_seconds));
            entry.0 += usize::from(row.expression != neutral);
        }
        for (identity, (targets, seconds)) in &identities {
            println!("{identity:<12} {:<12} {targets:>8} {seconds:>10.3}", method.name());
        }
        let count = identities.len().max(1) as f64;
        let recorded = identities.values().map(|(_, s)| s).sum::<f64>() / count;
        totals.push((method.name().to_string(), identities.len(), recorded, wall, wall / count));
    }
    println!(
        "{:<12} {:>10} {:>18} {:>14} {:>16}",
        "method", "identities", "mean identity s", "stage wall s", "wall / identity"
    );
    for (method, identities, recorded, wall, per) in totals {
        println!("{method:<12} {identities:>10} {recorded:>18.3} {wall:>14.2} {per:>16.3}");
    }
    Ok(())
}
