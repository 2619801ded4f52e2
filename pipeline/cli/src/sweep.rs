//! `rhpipe run -m key=a,b [key2=c,d] ...`: a Hydra-style sweep. Every combination of the
//! swept values is one variant, run like `rhpipe run` with those overrides (variants share
//! whatever upstream output their keys have in common — content addressing does that), each
//! writing its report under `<report.out>/variants/<label>/`; then the variants' Table 1
//! side by side in `<report.out>/ablation.{md,csv,tex}` (the paper's ablation tables).

use crate::args::CommandArgs;
use anyhow::Context;
use std::process::ExitCode;

/// An unquoted, unbracketed value with commas is a sweep axis.
fn axis(value: &str) -> Option<Vec<String>> {
    let plain = !value.contains(['[', ']', '{', '}', '\'', '"']);
    (plain && value.contains(',')).then(|| value.split(',').map(str::to_string).collect())
}

pub fn sweep(raw: &[String]) -> anyhow::Result<ExitCode> {
    let mut fixed = Vec::new();
    let mut axes: Vec<(String, Vec<String>)> = Vec::new();
    for arg in raw {
        match arg.split_once('=').and_then(|(k, v)| axis(v).map(|values| (k.to_string(), values))) {
            Some(a) => axes.push(a),
            None => fixed.push(arg.clone()),
        }
    }
    anyhow::ensure!(!axes.is_empty(), "-m (multirun) needs at least one swept key, e.g. register.anchors=300,3000");
    let base_engine = crate::build_engine(&CommandArgs::parse(&fixed)?).map_err(|e| anyhow::anyhow!("{e}"))?;
    let report: rhpipe_stages::report::ReportConfig = base_engine.tree().section("report")?;
    let mut variants: Vec<Vec<(String, String)>> = vec![Vec::new()];
    for (key, values) in &axes {
        variants = variants.into_iter().flat_map(|v| values.iter().map(move |value| [v.clone(), vec![(key.clone(), value.clone())]].concat())).collect();
    }
    let mut results = Vec::new();
    for (n, variant) in variants.iter().enumerate() {
        let label = variant.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(" ");
        let folder = report.out.join("variants").join(label.replace([' ', '/'], "_"));
        println!("== variant {}/{}: {label}", n + 1, variants.len());
        let mut args = fixed.clone();
        args.extend(variant.iter().map(|(k, v)| format!("{k}={v}")));
        args.push(format!("report.out={}", folder.display()));
        let parsed = CommandArgs::parse(&args)?;
        let engine = crate::build_engine(&parsed).map_err(|e| anyhow::anyhow!("variant {label}: {e}"))?;
        let code = crate::run(&engine, &parsed.control, "run", &args)?;
        if code != ExitCode::SUCCESS {
            return Ok(code);
        }
        results.push((label, engine.read_output("evaluate").context("the sweep compares the variants' evaluate results")?));
    }
    let files = rhpipe_stages::report::ablation(&results, &report).map_err(|e| anyhow::anyhow!("{e}"))?;
    for (name, bytes) in &files {
        let path = report.out.join(name);
        std::fs::create_dir_all(&report.out).with_context(|| report.out.display().to_string())?;
        rhpipe_engine::store::write_atomic(&path, bytes)?;
    }
    println!("\nablation: {}\n{}", report.out.join("ablation.md").display(), String::from_utf8_lossy(&files.iter().find(|f| f.0 == "ablation.md").map(|f| f.1.clone()).unwrap_or_default()));
    Ok(ExitCode::SUCCESS)
}
