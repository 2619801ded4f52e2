//! `rhpipe run -m key=a,b [key2=c,d] ...`: a Hydra-style sweep. Every combination of the
//! swept values is one variant, run like `rhpipe run` with those overrides (variants share
//! whatever upstream output their keys have in common — content addressing does that), each
//! writing its report under `<report.out>/variants/<label>/`; then the variants' Table 1
//! side by side in `<report.out>/ablation.{md,csv,tex}` (the paper's ablation tables).
//!
//! Ablations change one thing at a time, which a product of axes cannot say: `sweep=FILE`
//! names the variants (each a set of overrides) and, optionally, the stages every variant
//! runs in order (e.g. `[train, report]`: a variant trains its own network, then scores it):
//!
//! ```yaml
//! stages: [train, report]
//! overrides:              # every variant; {variant} is replaced by the variant's label
//!   train.publish: .rhpipe/ablation/{variant}.safetensors
//! variants:
//!   full: {}
//!   without_local_matcher: {train.model.local_matcher: false}
//! ```
//!
//! Axes given on the command line multiply the file's variants. `{variant}` stands for the
//! whole label, the axes' settings included (`full_train.seed=2`, the variant's report
//! folder): the seeds of one variant publish to their own weights, not each over the last.

use crate::args::CommandArgs;
use anyhow::Context;
use serde::Deserialize;
use std::path::Path;
use std::process::ExitCode;

/// A `sweep=FILE`: named variants of overrides.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    /// Stages each variant runs, in order (default: the command's `stage=`, or the whole DAG).
    #[serde(default)]
    stages: Vec<String>,
    /// Overrides of every variant.
    #[serde(default)]
    overrides: serde_yaml::Mapping,
    /// Variant name -> its overrides (applied after `overrides`), in the file's order (the
    /// ablation table's).
    variants: serde_yaml::Mapping,
}

/// A YAML value as the text of a `key=value` override (`{variant}` left for [`sweep`] to
/// replace, once the axes have made the label).
fn override_text(value: &serde_yaml::Value) -> anyhow::Result<String> {
    Ok(match value {
        serde_yaml::Value::String(s) => s.clone(),
        serde_yaml::Value::Bool(b) => b.to_string(),
        serde_yaml::Value::Number(n) => n.to_string(),
        serde_yaml::Value::Null => "null".into(),
        serde_yaml::Value::Sequence(items) => {
            format!("[{}]", items.iter().map(override_text).collect::<anyhow::Result<Vec<_>>>()?.join(","))
        }
        other => anyhow::bail!("a sweep override is a scalar or a list, not {other:?}"),
    })
}

/// The file's variants as (name, overrides), and its stages.
fn read_sweep_file(path: &Path) -> anyhow::Result<(Vec<(String, Vec<String>)>, Vec<String>)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("sweep file {}", path.display()))?;
    let file: SweepFile = serde_yaml::from_str(&text).with_context(|| format!("sweep file {}", path.display()))?;
    anyhow::ensure!(!file.variants.is_empty(), "sweep file {}: no variants", path.display());
    let text_of = |key: &serde_yaml::Value| {
        key.as_str()
            .map(str::to_string)
            .with_context(|| format!("sweep file {}: {key:?} is not a name", path.display()))
    };
    let mut variants = Vec::new();
    for (name, own) in &file.variants {
        let name = text_of(name)?;
        let empty = serde_yaml::Mapping::new();
        let own = match own {
            serde_yaml::Value::Mapping(m) => m,
            serde_yaml::Value::Null => &empty,
            other => {
                anyhow::bail!("sweep file {}, variant {name}: overrides are a mapping, not {other:?}", path.display())
            }
        };
        let overrides = file
            .overrides
            .iter()
            .chain(own)
            .map(|(k, v)| Ok(format!("{}={}", text_of(k)?, override_text(v)?)))
            .collect::<anyhow::Result<Vec<_>>>()
            .with_context(|| format!("sweep file {}, variant {name}", path.display()))?;
        variants.push((name, overrides));
    }
    Ok((variants, file.stages))
}

/// An unquoted, unbracketed value with commas is a sweep axis.
fn axis(value: &str) -> Option<Vec<String>> {
    let plain = !value.contains(['[', ']', '{', '}', '\'', '"']);
    (plain && value.contains(',')).then(|| value.split(',').map(str::to_string).collect())
}

/// One run of a sweep.
#[derive(Debug, PartialEq)]
struct Variant {
    /// The file's variant name and the axes' settings: `full train.seed=2`.
    label: String,
    /// The label as a file name (its report folder, and what `{variant}` stands for).
    name: String,
    /// Its overrides, `{variant}` replaced.
    overrides: Vec<String>,
}

/// The file's variants (`named`) times every axis value, in that order.
fn multiplied(named: Vec<(String, Vec<String>)>, axes: &[(String, Vec<String>)]) -> Vec<Variant> {
    let mut variants = named;
    for (key, values) in axes {
        variants = variants
            .into_iter()
            .flat_map(|(label, overrides)| {
                values.iter().map(move |value| {
                    let setting = format!("{key}={value}");
                    let label = if label.is_empty() { setting.clone() } else { format!("{label} {setting}") };
                    (label, [overrides.clone(), vec![setting]].concat())
                })
            })
            .collect();
    }
    variants
        .into_iter()
        .map(|(label, overrides)| {
            let name = label.replace([' ', '/'], "_");
            let overrides = overrides.iter().map(|o| o.replace("{variant}", &name)).collect();
            Variant { label, name, overrides }
        })
        .collect()
}

pub fn sweep(raw: &[String]) -> anyhow::Result<ExitCode> {
    let mut fixed = Vec::new();
    let mut axes: Vec<(String, Vec<String>)> = Vec::new();
    let mut named: Vec<(String, Vec<String>)> = vec![(String::new(), Vec::new())];
    let mut stages: Vec<Option<String>> = vec![None];
    for arg in raw {
        if let Some(path) = arg.strip_prefix("sweep=") {
            let (variants, file_stages) = read_sweep_file(Path::new(path))?;
            named = variants;
            if !file_stages.is_empty() {
                stages = file_stages.into_iter().map(Some).collect();
            }
            continue;
        }
        match arg.split_once('=').and_then(|(k, v)| axis(v).map(|values| (k.to_string(), values))) {
            Some(a) => axes.push(a),
            None => fixed.push(arg.clone()),
        }
    }
    anyhow::ensure!(
        !axes.is_empty() || named.len() > 1 || !named[0].0.is_empty(),
        "-m (multirun) needs at least one swept key, e.g. register.anchors=300,3000, or sweep=FILE"
    );
    if stages[0].is_some() {
        fixed.retain(|a| !a.starts_with("stage="));
    }
    let base_engine = crate::build_engine(&CommandArgs::parse(&fixed)?).map_err(|e| anyhow::anyhow!("{e}"))?;
    let report: rhpipe_stages::report::ReportConfig = base_engine.tree().section("report")?;
    let variants = multiplied(named, &axes);
    let mut results = Vec::new();
    for (n, Variant { label, name, overrides }) in variants.iter().enumerate() {
        let folder = report.out.join("variants").join(name);
        println!("== variant {}/{}: {label}", n + 1, variants.len());
        let mut args = fixed.clone();
        args.extend(overrides.iter().cloned());
        args.push(format!("report.out={}", folder.display()));
        let mut engine = None;
        for stage in &stages {
            let mut stage_args = args.clone();
            stage_args.extend(stage.as_ref().map(|s| format!("stage={s}")));
            let parsed = CommandArgs::parse(&stage_args)?;
            let built = crate::build_engine(&parsed).map_err(|e| anyhow::anyhow!("variant {label}: {e}"))?;
            let code = super::run(&built, &parsed.control, "run", &stage_args)?;
            if code != ExitCode::SUCCESS {
                return Ok(code);
            }
            engine = Some(built);
        }
        let engine = engine.context("a sweep runs at least one stage")?;
        results.push((
            label.clone(),
            engine.read_output("evaluate").context("the sweep compares the variants' evaluate results")?,
        ));
    }
    let files = rhpipe_stages::report::ablation(&results, &report).map_err(|e| anyhow::anyhow!("{e}"))?;
    for (name, bytes) in &files {
        let path = report.out.join(name);
        std::fs::create_dir_all(&report.out).with_context(|| report.out.display().to_string())?;
        rhpipe_engine::store::write_atomic(&path, bytes)?;
    }
    println!(
        "\nablation: {}\n{}",
        report.out.join("ablation.md").display(),
        String::from_utf8_lossy(&files.iter().find(|f| f.0 == "ablation.md").map(|f| f.1.clone()).unwrap_or_default())
    );
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sweep_file_variants_keep_their_order_and_name_their_paths() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ablation.yaml");
        let text = "stages: [train, report]\noverrides:\n  train.publish: w/{variant}.safetensors\n  register.methods: [reghead, optim]\nvariants:\n  full:\n  knn: {train.model.neighbourhood: knn, train.anchors: 300}\n  b_last: {train.fixed_anchors: true}\n";
        std::fs::write(&path, text).unwrap();
        let (variants, stages) = read_sweep_file(&path).unwrap();
        assert_eq!(stages, ["train", "report"]);
        let names: Vec<&str> = variants.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["full", "knn", "b_last"], "the file's order, not sorted");
        assert_eq!(variants[0].1, ["train.publish=w/{variant}.safetensors", "register.methods=[reghead,optim]"]);
        assert_eq!(variants[1].1[2..], ["train.model.neighbourhood=knn".to_string(), "train.anchors=300".into()]);
        for run in multiplied(variants.clone(), &[]) {
            for o in &run.overrides {
                rhpipe_engine::overrides::parse_override(o).unwrap();
            }
        }
        // Seeds multiplying a variant publish to their own weights (they overwrote one file).
        let seeds = [("train.seed".to_string(), vec!["1".to_string(), "2".into()])];
        let runs = multiplied(variants[..1].to_vec(), &seeds);
        assert_eq!(runs[1].label, "full train.seed=2");
        assert_eq!(runs[1].name, "full_train.seed=2");
        assert_eq!(runs[0].overrides[0], "train.publish=w/full_train.seed=1.safetensors");
        assert_eq!(runs[1].overrides[0], "train.publish=w/full_train.seed=2.safetensors");
        assert_eq!(runs[1].overrides[2], "train.seed=2");
        let alone = multiplied(variants[..1].to_vec(), &[]);
        assert_eq!(alone[0].overrides[0], "train.publish=w/full.safetensors");
        std::fs::write(&path, "variants:\n  bad: {train.model: {width: 8}}\n").unwrap();
        let err = read_sweep_file(&path).unwrap_err();
        assert!(format!("{err:#}").contains("variant bad"), "{err:#}");
    }
}
