//! `rhpipe bench register`: each anchor method's registration time per identity.

use rhpipe_engine::Engine;

/// `rhpipe bench register [key=value ...]`: runs the DAG up to `voxelize` (the fixture by
/// default), then times each anchor method of `register.methods` (`optim`, `reghead`) on
/// each identity alone, over every core.
pub fn bench_register(engine: &Engine) -> anyhow::Result<()> {
    engine.run(&rhpipe_engine::RunOptions { target: Some("voxelize".into()), ..Default::default() })?;
    let config: rhpipe_stages::register::RegisterConfig = engine.tree().section("register")?;
    let (align, voxelize) = (engine.read_output("align")?, engine.read_output("voxelize")?);
    let times =
        rhpipe_stages::register::bench_methods(&align, &voxelize, &config, &engine.config().vocabulary.neutral)?;
    println!("register benchmark: K = {} anchors (reghead: as trained unless register.reghead.anchors), N = {} queries, {} target samples (reghead_fit: {}, {} local iteration(s)), {} threads, one identity at a time", config.anchors, config.queries, config.target_samples, config.reghead_fit.target_samples, config.reghead_fit.fine_iterations, rayon::current_num_threads());
    println!("{:<12} {:<10} {:>8} {:>10}", "identity", "method", "targets", "seconds");
    for (identity, method, targets, seconds) in &times {
        println!("{identity:<12} {method:<10} {targets:>8} {seconds:>10.3}");
    }
    let methods: std::collections::BTreeSet<&String> = times.iter().map(|t| &t.1).collect();
    for method in methods {
        let mine: Vec<f64> = times.iter().filter(|t| &t.1 == method).map(|t| t.3).collect();
        println!("{:<12} {method:<10} {:>8} {:>10.3}", "mean", "", mine.iter().sum::<f64>() / mine.len().max(1) as f64);
    }
    Ok(())
}
