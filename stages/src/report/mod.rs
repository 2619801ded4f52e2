//! Stage `report` (global): the paper's tables from every `evaluate` shard, as Markdown, CSV
//! and LaTeX (booktabs, the best value per column in bold), per-identity contact sheets and
//! one `index.html` that shows the tables and links the sheets.
//!
//! | file | what |
//! |---|---|
//! | `table1.{md,csv,tex}` | one row per method: PSNR, SSIM, LPIPS, CD, D-Err., N-Cons., Sil. IoU, Time (Table 1) |
//! | `per_expression.{md,csv,tex}` | the same per (expression, method) |
//! | `local_amplitude.{md,csv,tex}` | Region, Expression, Target amp. depth (canonical units) and RGB, per method depth %, RGB % and composite % (the mean of the two); the open-mouth row comes from the registration neutral's amplitude-only rows |
//! | `ground_truth.{md,csv,tex}` | with ground truth (the fixture): `register`'s mean per-vertex error per method |
//! | `sheets/<identity>.png` | per expression a row: target, then per method prediction and per-pixel error heatmap |
//! | `index.html` | the tables and the sheets: the first thing to open |
//!
//! Aggregation: a metric is the mean over views (`evaluate`'s `mean` rows), then over
//! items; sums are f64 in sorted (identity, expression, method) order and numbers have a
//! fixed format, so the files are bit-identical on re-runs whatever the thread or shard
//! count. (Plain sorted sums rather than a polars group-by: a parallel group-by does not
//! promise a summation order, and the last digit of a table must not depend on it.) The
//! `Time` column is the measured runtime; `runtime=false` leaves it out (for byte-for-byte
//! comparisons between separately computed runs). Results computed under different
//! protocols (`evaluate`'s `protocol` column) are refused, naming the field that differs.
//!
//! The output table holds the files themselves (one row per file: `path`, `bytes`); after
//! every run `rhpipe run` writes them under `report.out` (atomically, file by file), so a
//! deleted or edited report folder comes back from the cache.

mod config;
mod markup;
mod publish;
mod sheets;
mod tables;

use crate::evaluate::Evaluate;
use crate::register::Register;
use markup::*;
use sheets::*;
use tables::*;

pub use config::{ReportConfig, ReportError};
pub use markup::{Cell, Table};
pub use publish::publish;
pub use tables::ablation;

use crate::evaluate::{Amplitude, Row as EvalRow};
use crate::table;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::{Item, ShardContext, ShardOutput, Stage, StageError, StageKind};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

pub struct Report;

crate::table_row! {
    /// A row of `report`'s table: one file of the report.
    pub struct ReportFile<'a> {
        /// Relative to `report.out`.
        pub path: &'a str,
        pub bytes: &'a [u8],
    }
}

/// `evaluate`'s `mean` rows (sorted by identity, expression, method), their protocol and
/// LPIPS status; an error if the shards were computed under different protocols.
fn read_rows(evaluate: &[RecordBatch]) -> Result<(Vec<EvalRow>, String, String), StageError> {
    let mut rows = Vec::new();
    let mut protocol: Option<serde_json::Value> = None;
    let mut lpips_status = String::new();
    for read in crate::evaluate::read(evaluate)? {
        let p: serde_json::Value = serde_json::from_str(read.protocol).unwrap_or_default();
        match &protocol {
            None => protocol = Some(p),
            Some(first) => check_same_protocol((first, ""), (&p, ""))?,
        }
        lpips_status = read.lpips_status.to_string();
        if read.row.view == "mean" {
            rows.push(read.row);
        }
    }
    rows.sort_by(|a, b| (&a.identity, &a.expression, &a.method).cmp(&(&b.identity, &b.expression, &b.method)));
    Ok((rows, protocol.map(|p| p.to_string()).unwrap_or_default(), lpips_status))
}

/// An error naming the first field where two protocols differ, with each side's value and
/// its label (a sweep variant's, or none); `Ok` when they are equal.
fn check_same_protocol(
    (a, a_label): (&serde_json::Value, &str),
    (b, b_label): (&serde_json::Value, &str),
) -> Result<(), ReportError> {
    if a == b {
        return Ok(());
    }
    let (a, b) = (a.as_object().cloned().unwrap_or_default(), b.as_object().cloned().unwrap_or_default());
    let field = a.keys().chain(b.keys()).find(|k| a.get(*k) != b.get(*k)).cloned().unwrap_or_default();
    let show = |m: &serde_json::Map<String, serde_json::Value>, label: &str| {
        let value = m.get(&field).map(|v| v.to_string()).unwrap_or_else(|| "absent".into());
        if label.is_empty() {
            value
        } else {
            format!("{value} ({label})")
        }
    };
    Err(ReportError::MixedProtocols { a: show(&a, a_label), b: show(&b, b_label), field })
}

/// Identities a learned method was trained on (`register`'s `trained_on`): no table may
/// score a model on its own training heads, so they are left out of every table.
fn training_identities(register: &[RecordBatch]) -> BTreeSet<String> {
    let rows = crate::register::Score::read(register).unwrap_or_default();
    rows.iter().filter(|r| r.trained_on == Some(true)).map(|r| r.identity.to_string()).collect()
}

/// `batches` without the rows of `identities`.
fn without(batches: &[RecordBatch], identities: &BTreeSet<String>) -> Result<Vec<RecordBatch>, StageError> {
    if identities.is_empty() {
        return Ok(batches.to_vec());
    }
    let mut out = Vec::new();
    for b in batches {
        let rows = table::IdentityOf::read(std::slice::from_ref(b))?;
        let keep: arrow::array::BooleanArray = rows.iter().map(|r| Some(!identities.contains(r.identity))).collect();
        out.push(arrow::compute::filter_record_batch(b, &keep)?);
    }
    Ok(out)
}

pub fn build(
    evaluate: &[RecordBatch],
    register: &[RecordBatch],
    config: &ReportConfig,
) -> Result<Vec<(String, Vec<u8>)>, StageError> {
    let trained = training_identities(register);
    let (evaluate, register) = (without(evaluate, &trained)?, without(register, &trained)?);
    let (all_rows, protocol, lpips_status) = read_rows(&evaluate)?;
    let rows: Vec<EvalRow> = all_rows.iter().filter(|r| r.is_scored()).cloned().collect();
    let methods = methods_of(&rows);
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    let mut tables: Vec<(&str, Table)> = Vec::new();
    let keys: Vec<(Option<String>, String)> = methods.iter().map(|m| (None, m.clone())).collect();
    tables.push(("table1", metric_table("Table 1: quantitative comparison", &rows, &keys, config, &lpips_status)));
    let expressions: BTreeSet<&str> = rows.iter().map(|r| r.expression.as_str()).collect();
    let keys: Vec<(Option<String>, String)> =
        expressions.iter().flat_map(|e| methods.iter().map(move |m| (Some(e.to_string()), m.clone()))).collect();
    tables.push(("per_expression", metric_table("Per expression", &rows, &keys, config, &lpips_status)));
    tables.push(("local_amplitude", amplitude_table(&all_rows, config)));
    if let Some(t) = ground_truth_table(&register) {
        tables.push(("ground_truth", t));
    }
    if !trained.is_empty() {
        let note = format!("Held-out identities only: {} identities the `reghead` weights were trained on are left out of every table ({}).", trained.len(), trained.iter().cloned().collect::<Vec<_>>().join(", "));
        tables.iter_mut().for_each(|(_, t)| t.notes.push(note.clone()));
    }
    for (name, t) in &tables {
        files.push((format!("{name}.md"), t.markdown().into_bytes()));
        files.push((format!("{name}.tex"), t.latex().into_bytes()));
        files.push((format!("{name}.csv"), t.csv().into_bytes()));
    }
    let mut by_identity: BTreeMap<&str, Vec<&EvalRow>> = BTreeMap::new();
    for r in &rows {
        by_identity.entry(r.identity.as_str()).or_default().push(r);
    }
    let mut sheets = Vec::new();
    for (id, of) in by_identity.iter().take(config.sheets) {
        let png = contact_sheet(of, &methods)?;
        if !png.is_empty() {
            files.push((format!("sheets/{id}.png"), png));
            sheets.push(*id);
        }
    }
    let mut html = String::from("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>rhpipe report</title>\n<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin-bottom:1em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}td:first-child,th:first-child{text-align:left}img{max-width:100%}</style></head><body>\n<h1>rhpipe report</h1>\n");
    for (name, t) in &tables {
        html.push_str(&t.html());
        html.push_str(&format!("<p>Files: <a href=\"{name}.md\">Markdown</a> · <a href=\"{name}.csv\">CSV</a> · <a href=\"{name}.tex\">LaTeX</a></p>\n"));
    }
    // The viewer is written by `rhpipe view` (default: `<report.out>/viewer/`) and needs a
    // server (browsers do not fetch GLBs over file://): the link works once it is served.
    html.push_str("<h2>Viewer</h2>\n<p>The blendshapes with sliders, methods side by side, a grid of identities and playback: <a href=\"viewer/index.html\">viewer/index.html</a>, written and served (on loopback) by <code>rhpipe view serve=true</code>.</p>\n");
    html.push_str(&format!("<h2>Contact sheets</h2>\n<p>Per expression (rows): the target, then for each method ({}) its prediction and the per-pixel error.</p>\n", methods.join(", ")));
    if by_identity.len() > config.sheets {
        html.push_str(&format!(
            "<p>Sheets of the first {} of the {} identities (`report.sheets`).</p>\n",
            config.sheets,
            by_identity.len()
        ));
    }
    for id in &sheets {
        html.push_str(&format!(
            "<h3>{id}</h3>\n<a href=\"sheets/{id}.png\"><img src=\"sheets/{id}.png\" alt=\"contact sheet {id}\"></a>\n"
        ));
    }
    html.push_str(&format!(
        "<h2>Protocol</h2>\n<pre>{}</pre>\n</body></html>\n",
        protocol.replace('&', "&amp;").replace('<', "&lt;")
    ));
    files.push(("index.html".into(), html.into_bytes()));
    files.sort();
    Ok(files)
}

impl Stage for Report {
    type Config = ReportConfig;
    const NAME: &'static str = "report";
    const CODE_VERSION: u32 = 2;
    const HAS_SUMMARY: bool = true;
    const UPSTREAM: &'static [&'static str] = &[Evaluate::NAME, Register::NAME];
    /// `register`'s scores only: its meshes would be 360 MB per 64 identities.
    const UPSTREAM_COLUMNS: &'static [(&'static str, &'static [&'static str])] =
        &[(Register::NAME, crate::register::SCORE_COLUMNS)];
    const KIND: StageKind = StageKind::Global;

    fn output_schema(&self) -> SchemaRef {
        ReportFile::schema()
    }

    fn run_shard(&self, ctx: &ShardContext, config: &ReportConfig, _items: &[Item]) -> Result<ShardOutput, StageError> {
        let files = build(ctx.upstream(Evaluate::NAME)?, ctx.upstream(Register::NAME)?, config)?;
        let rows: Vec<ReportFile> = files.iter().map(|(path, bytes)| ReportFile { path, bytes }).collect();
        Ok(ShardOutput { table: ReportFile::write(&rows)?, rejections: Vec::new() })
    }

    /// Writes the files under `report.out` and shows where, with Table 1.
    fn summary(&self, config: &ReportConfig, output: &[RecordBatch]) -> Option<String> {
        let index = match publish(output, &config.out) {
            Ok(index) => index,
            Err(e) => return Some(format!("could not write the report under {}: {e}", config.out.display())),
        };
        let table1 = std::fs::read_to_string(config.out.join("table1.md")).unwrap_or_default();
        Some(format!("{}\n{table1}", index.display()))
    }
}
