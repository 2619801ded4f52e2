//! `rhpipe dag`, `status`, `show` and `clean`: what the cache holds.

use crate::args::Control;
use anyhow::Context;
use rhpipe_engine::{Engine, Freshness};

pub fn dag(engine: &Engine) -> anyhow::Result<()> {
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
            _ => plan.shown_freshness(),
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
