//! `rhpipe dag`, `status`, `show` and `clean`: what the cache holds.

use crate::args::Control;
use anyhow::Context;
use rhpipe_engine::{Engine, Freshness, StagePlan};
use rhpipe_stages::register::{RegheadMethodConfig, RegisterConfig};

pub fn dag(engine: &Engine) -> anyhow::Result<()> {
    let plans = engine.plan()?;
    println!("{:<10} {:<24} {:<34} status", "stage", "upstream", "key");
    for plan in &plans {
        let upstream = if plan.upstream.is_empty() { "-".to_string() } else { plan.upstream.join(",") };
        println!("{:<10} {:<24} {:<34} {}", plan.name, upstream, plan.key, shown_state(engine, plan));
    }
    let edges: Vec<String> =
        plans.iter().flat_map(|p| p.upstream.iter().map(move |u| format!("{u} -> {}", p.name))).collect();
    if !edges.is_empty() {
        println!("edges: {}", edges.join(", "));
    }
    Ok(())
}

pub fn status(engine: &Engine) -> anyhow::Result<()> {
    let plans = engine.plan()?;
    println!("cache: {}", engine.store().root().display());
    for plan in &plans {
        let totals = engine.totals(plan);
        let (rows, rejected) = (totals.rows, totals.rejected());
        let shards = match totals.shards {
            Some((done, count)) => format!("{done}/{count} shards"),
            None => "0 shards".to_string(),
        };
        let state = match &plan.freshness {
            Freshness::Fresh => "done".to_string(),
            _ => shown_state(engine, plan),
        };
        println!("{:<10} {:<12} {:>7} rows {:>5} rejected  {state}", plan.name, shards, rows, rejected);
    }
    let profile = crate::slurm::slurm_profile(engine)?;
    if let Some((record, stages)) = rhpipe_slurm::latest_status(&profile.run_dir)? {
        println!("slurm run {} ({}):", record.run_id, record.folder.display());
        crate::slurm::print_slurm_states(&stages);
    }
    Ok(())
}

/// A stage's state as `dag` and `status` show it. A `train` that never ran is not work left
/// undone when `register` runs the network on other weights (the committed ones by
/// default): the line says which.
fn shown_state(engine: &Engine, plan: &StagePlan) -> String {
    let shown = plan.shown_freshness();
    if plan.name != "train" || plan.freshness != Freshness::Missing {
        return shown;
    }
    let Ok(register) = engine.tree().section::<RegisterConfig>("register") else { return shown };
    if !register.methods.iter().any(|m| m.uses_network()) {
        return format!("{shown}; register.methods runs no network");
    }
    let weights = &register.reghead.weights;
    let origin = if *weights == RegheadMethodConfig::default().weights { ", committed with rhpipe" } else { "" };
    let presence = if weights.is_file() { "" } else { " (no such file)" };
    format!("{shown}; reghead's weights: {}{presence} (register.reghead.weights{origin})", weights.display())
}

pub fn show(engine: &Engine, control: &Control) -> anyhow::Result<()> {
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

pub fn clean(engine: &Engine, control: &Control) -> anyhow::Result<()> {
    let removed = engine.clean(control.stage.as_deref())?;
    if removed.is_empty() {
        println!("nothing to clean");
    }
    for dir in removed {
        println!("removed {}", dir.display());
    }
    Ok(())
}
