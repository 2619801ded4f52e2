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

use crate::evaluate::{Amplitude, Row as EvalRow};
use crate::table::{self, column};
use rhpipe_engine::arrow::array::{ArrayRef, BinaryArray, StringArray};
use rhpipe_engine::arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::{Item, ShardContext, ShardOutput, Stage, StageError, StageKind};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// `report:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReportConfig {
    /// Where `rhpipe run` writes the report's files.
    pub out: PathBuf,
    /// Include the measured `Time` column.
    pub runtime: bool,
    /// Rows of the local-amplitude table: region -> expressions (those evaluated are shown).
    pub amplitude_rows: BTreeMap<String, Vec<String>>,
    /// Contact sheets for at most this many identities, the first in identity order (0: none).
    /// Each is a PNG of ~0.2 MB held in the report's table and one `<img>` in `index.html`:
    /// the release's 33,724 would make a 6 GB report (over the 2 GiB of one binary column)
    /// that no browser opens.
    pub sheets: usize,
}

impl Default for ReportConfig {
    fn default() -> Self {
        let rows = |v: &[&str]| v.iter().map(|s| s.to_string()).collect();
        ReportConfig {
            out: PathBuf::from(".rhpipe/report"),
            runtime: true,
            amplitude_rows: BTreeMap::from([
                (
                    "eye".to_string(),
                    rows(&["close_m_close_e", "close_m_0_25o_e", "close_m_halfo_e", "close_m_0_75o_e"]),
                ),
                ("mouth".to_string(), rows(&["frown", "close_m_smile", "halfo_m_o_e", "open_m_open_e"])),
            ]),
            sheets: 100,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("evaluate results were computed under different protocols: `{field}` is {a} in some rows and {b} in others; re-run evaluate with one protocol")]
    MixedProtocols { field: String, a: String, b: String },
    #[error("cannot draw a contact sheet: {0}")]
    Image(String),
}

pub struct Report;

pub fn output_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![Field::new("path", DataType::Utf8, false), Field::new("bytes", DataType::Binary, false)]))
}

/// A column of a table: header, whether higher is better, decimals.
/// In `evaluate::METRIC_COLUMNS` order.
struct Metric {
    header: &'static str,
    higher_is_better: bool,
    decimals: usize,
}

const METRICS: [Metric; 7] = [
    Metric { header: "PSNR ↑", higher_is_better: true, decimals: 4 },
    Metric { header: "SSIM ↑", higher_is_better: true, decimals: 4 },
    Metric { header: "LPIPS ↓", higher_is_better: false, decimals: 4 },
    Metric { header: "CD ↓", higher_is_better: false, decimals: 5 },
    Metric { header: "D-Err. ↓", higher_is_better: false, decimals: 5 },
    Metric { header: "N-Cons. ↑", higher_is_better: true, decimals: 4 },
    Metric { header: "Sil. IoU ↑", higher_is_better: true, decimals: 4 },
];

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
            Some(first) if *first != p => {
                let (a, c) =
                    (first.as_object().cloned().unwrap_or_default(), p.as_object().cloned().unwrap_or_default());
                let field = a.keys().chain(c.keys()).find(|k| a.get(*k) != c.get(*k)).cloned().unwrap_or_default();
                let show = |m: &serde_json::Map<String, serde_json::Value>| {
                    m.get(&field).map(|v| v.to_string()).unwrap_or_else(|| "absent".into())
                };
                return Err(ReportError::MixedProtocols { field: field.clone(), a: show(&a), b: show(&c) }.into());
            }
            _ => {}
        }
        lpips_status = read.lpips_status.to_string();
        if read.row.view == "mean" {
            rows.push(read.row);
        }
    }
    rows.sort_by(|a, b| (&a.identity, &a.expression, &a.method).cmp(&(&b.identity, &b.expression, &b.method)));
    Ok((rows, protocol.map(|p| p.to_string()).unwrap_or_default(), lpips_status))
}

/// A table: header and rows of cells (None = missing), plus which columns get a bold best.
pub struct Table {
    pub title: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<Cell>>,
    pub notes: Vec<String>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Cell {
    Text(String),
    /// A number, its formatted text, and whether it is the column's best.
    Number {
        value: f64,
        text: String,
        best: bool,
    },
    Missing,
}

impl Cell {
    fn plain(&self) -> String {
        match self {
            Cell::Text(t) => t.clone(),
            Cell::Number { text, .. } => text.clone(),
            Cell::Missing => "—".into(),
        }
    }
}

fn number(value: Option<f64>, decimals: usize) -> Cell {
    match value {
        Some(v) if v.is_infinite() => {
            Cell::Number { value: v, text: if v > 0.0 { "inf".into() } else { "-inf".into() }, best: false }
        }
        Some(v) if v.is_finite() => Cell::Number { value: v, text: format!("{v:.decimals$}"), best: false },
        _ => Cell::Missing,
    }
}

/// Marks the best number of each listed column (`true`: higher is better).
fn mark_best(rows: &mut [Vec<Cell>], columns: &[(usize, bool)]) {
    for &(c, higher) in columns {
        let values: Vec<f64> = rows
            .iter()
            .filter_map(|r| if let Cell::Number { value, .. } = r[c] { Some(value) } else { None })
            .collect();
        if values.len() < 2 {
            continue;
        }
        let best = values.iter().copied().fold(if higher { f64::NEG_INFINITY } else { f64::INFINITY }, |a, b| {
            if higher {
                a.max(b)
            } else {
                a.min(b)
            }
        });
        for r in rows.iter_mut() {
            if let Cell::Number { value, best: b, .. } = &mut r[c] {
                *b = *value == best;
            }
        }
    }
}

impl Table {
    pub fn markdown(&self) -> String {
        let mut out = format!(
            "**{}**\n\n| {} |\n|{}|\n",
            self.title,
            self.header.join(" | "),
            self.header.iter().map(|_| "---").collect::<Vec<_>>().join("|")
        );
        for row in &self.rows {
            let cells: Vec<String> = row
                .iter()
                .map(|c| if let Cell::Number { text, best: true, .. } = c { format!("**{text}**") } else { c.plain() })
                .collect();
            out.push_str(&format!("| {} |\n", cells.join(" | ")));
        }
        for n in &self.notes {
            out.push_str(&format!("\n{n}\n"));
        }
        out
    }

    pub fn csv(&self) -> String {
        let quote = |s: &str| {
            if s.contains([',', '"', '\n']) {
                format!("\"{}\"", s.replace('"', "\"\""))
            } else {
                s.to_string()
            }
        };
        let mut out = self.header.iter().map(|h| quote(h)).collect::<Vec<_>>().join(",") + "\n";
        for row in &self.rows {
            out.push_str(
                &(row
                    .iter()
                    .map(|c| if *c == Cell::Missing { String::new() } else { quote(&c.plain()) })
                    .collect::<Vec<_>>()
                    .join(",")
                    + "\n"),
            );
        }
        out
    }

    pub fn latex(&self) -> String {
        let escape = |s: &str| {
            s.replace('\\', "\\textbackslash{}")
                .replace('_', "\\_")
                .replace('%', "\\%")
                .replace('&', "\\&")
                .replace('#', "\\#")
                .replace('↑', "$\\uparrow$")
                .replace('↓', "$\\downarrow$")
                .replace('—', "--")
        };
        let mut out = format!(
            "% {}\n\\begin{{tabular}}{{l{}}}\n\\toprule\n",
            self.title,
            "c".repeat(self.header.len().saturating_sub(1))
        );
        out.push_str(&(self.header.iter().map(|h| escape(h)).collect::<Vec<_>>().join(" & ") + " \\\\\n\\midrule\n"));
        for row in &self.rows {
            let cells: Vec<String> = row
                .iter()
                .map(|c| {
                    if let Cell::Number { text, best: true, .. } = c {
                        format!("\\textbf{{{}}}", escape(text))
                    } else {
                        escape(&c.plain())
                    }
                })
                .collect();
            out.push_str(&(cells.join(" & ") + " \\\\\n"));
        }
        out.push_str("\\bottomrule\n\\end{tabular}\n");
        out
    }

    fn html(&self) -> String {
        let esc = |s: &str| s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
        let mut out = format!(
            "<h2>{}</h2>\n<table>\n<tr>{}</tr>\n",
            esc(&self.title),
            self.header.iter().map(|h| format!("<th>{}</th>", esc(h))).collect::<String>()
        );
        for row in &self.rows {
            out.push_str("<tr>");
            for c in row {
                match c {
                    Cell::Number { text, best: true, .. } => out.push_str(&format!("<td><b>{}</b></td>", esc(text))),
                    other => out.push_str(&format!("<td>{}</td>", esc(&other.plain()))),
                }
            }
            out.push_str("</tr>\n");
        }
        out.push_str("</table>\n");
        for n in &self.notes {
            out.push_str(&format!("<p>{}</p>\n", esc(n)));
        }
        out
    }
}

fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for v in values {
        sum += v?;
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

fn methods_of(rows: &[EvalRow]) -> Vec<String> {
    rows.iter().map(|r| r.method.clone()).collect::<BTreeSet<_>>().into_iter().collect()
}

/// The runtime per method: the mean over identities of the set's time.
fn runtime(rows: &[&EvalRow]) -> Option<f64> {
    let per_identity: BTreeMap<&str, f64> = rows.iter().map(|r| (r.identity.as_str(), r.seconds)).collect();
    mean(per_identity.values().map(|s| Some(*s)))
}

fn metric_table(
    title: &str,
    rows: &[EvalRow],
    keys: &[(Option<String>, String)],
    config: &ReportConfig,
    lpips_status: &str,
) -> Table {
    let mut header: Vec<String> = Vec::new();
    let by_expression = keys.iter().any(|(e, _)| e.is_some());
    if by_expression {
        header.push("Expression".into());
    }
    header.push("Method".into());
    header.extend(METRICS.iter().map(|m| m.header.to_string()));
    if config.runtime {
        header.push("Time ↓".into());
    }
    let mut body = Vec::new();
    for (expression, method) in keys {
        let selected: Vec<&EvalRow> = rows
            .iter()
            .filter(|r| r.method == *method && expression.as_ref().is_none_or(|e| r.expression == *e))
            .collect();
        let mut row = Vec::new();
        if let Some(e) = expression {
            row.push(Cell::Text(e.clone()));
        }
        row.push(Cell::Text(method.clone()));
        for (k, m) in METRICS.iter().enumerate() {
            row.push(number(mean(selected.iter().map(|r| r.metrics[k])), m.decimals));
        }
        if config.runtime {
            row.push(match runtime(&selected) {
                Some(s) => Cell::Number { value: s, text: format!("{s:.2} s"), best: false },
                None => Cell::Missing,
            });
        }
        body.push(row);
    }
    let offset = usize::from(by_expression) + 1;
    let mut best: Vec<(usize, bool)> =
        METRICS.iter().enumerate().map(|(k, m)| (offset + k, m.higher_is_better)).collect();
    if config.runtime {
        best.push((offset + METRICS.len(), false));
    }
    if by_expression {
        // Bold the best method within each expression.
        let mut start = 0;
        while start < body.len() {
            let e = body[start][0].clone();
            let end = (start..body.len()).find(|&i| body[i][0] != e).unwrap_or(body.len());
            mark_best(&mut body[start..end], &best);
            start = end;
        }
    } else {
        mark_best(&mut body, &best);
    }
    let mut notes = vec!["Means over the evaluation views, then over the (identity, expression) items; PSNR is at most 80 dB per view (identical renders; piq's convention).".to_string()];
    if !lpips_status.starts_with("ok") {
        notes.push(format!("LPIPS {lpips_status}."));
    }
    Table { title: title.into(), header, rows: body, notes }
}

/// `100 A_pred / A_target` for depth and RGB, and the composite: their mean.
fn amplitude_percents(depth: Option<(f64, f64)>, rgb: Option<(f64, f64)>) -> [Option<f64>; 3] {
    let pct = |ratio: Option<(f64, f64)>| ratio.and_then(|(t, p)| (t > 0.0).then(|| 100.0 * p / t));
    let (d, r) = (pct(depth), pct(rgb));
    [d, r, d.zip(r).map(|(a, b)| (a + b) / 2.0)]
}

fn amplitude_table(rows: &[EvalRow], config: &ReportConfig) -> Table {
    let methods = methods_of(rows);
    let mut header =
        vec!["Region".to_string(), "Expression".into(), "Target amp. depth".into(), "Target amp. RGB".into()];
    for m in &methods {
        header.extend([format!("{m} depth %"), format!("{m} RGB %"), format!("{m} composite %")]);
    }
    let mut body = Vec::new();
    for (region, expressions) in &config.amplitude_rows {
        let Some(region_index) = crate::segment::REGIONS.iter().position(|(name, _)| name == region) else { continue };
        for e in expressions {
            let of = |m: &str, a: Amplitude| -> Option<f64> {
                mean(
                    rows.iter()
                        .filter(|x| x.expression == *e && x.method == m)
                        .map(|x| x.amplitudes[a.slot(region_index)]),
                )
            };
            // A_target is the ground-truth pair's: the same for every method.
            let Some(first) = methods.first() else { continue };
            let (Some(target_depth), target_rgb) = (of(first, Amplitude::TargetDepth), of(first, Amplitude::TargetRgb))
            else {
                continue;
            };
            let mut row = vec![
                Cell::Text(region.clone()),
                Cell::Text(e.clone()),
                number(Some(target_depth), 4),
                number(target_rgb, 4),
            ];
            for m in &methods {
                let percents = amplitude_percents(
                    of(m, Amplitude::TargetDepth).zip(of(m, Amplitude::PredDepth)),
                    of(m, Amplitude::TargetRgb).zip(of(m, Amplitude::PredRgb)),
                );
                row.extend(percents.map(|v| match v {
                    Some(v) => Cell::Number { value: -(v - 100.0).abs(), text: format!("{v:.1}%"), best: false },
                    None => Cell::Missing,
                }));
            }
            body.push(row);
        }
    }
    // Per row and kind (depth, RGB, composite), the method closest to 100% is best (the
    // cell's value is -|pct - 100|).
    if methods.len() >= 2 {
        for row in &mut body {
            for kind in 0..3 {
                let cells: Vec<usize> = (0..methods.len()).map(|m| 4 + 3 * m + kind).collect();
                let best = cells
                    .iter()
                    .filter_map(|&c| if let Cell::Number { value, .. } = &row[c] { Some(*value) } else { None })
                    .fold(f64::NEG_INFINITY, f64::max);
                for &c in &cells {
                    if let Cell::Number { value, best: b, .. } = &mut row[c] {
                        *b = *value == best;
                    }
                }
            }
        }
    }
    Table {
        title: "Local amplitude".into(),
        header,
        rows: body,
        notes: vec!["Target amp.: A_target, the mean change between the ground-truth reference and target renders over the active pixels (inside the region, where that change exceeds the threshold; depth in head sizes, RGB as the mean |difference| over channels); method columns: 100 x A_pred / A_target for depth, for RGB, and the composite (their mean); closest to 100% in bold per kind.".into()],
    }
}

fn ground_truth_table(register: &[RecordBatch]) -> Option<Table> {
    let mut acc: BTreeMap<String, [(f64, usize); 3]> = BTreeMap::new();
    let mut rows = crate::register::read_scores(register).ok()?;
    rows.sort_by(|a, b| (a.identity, a.expression, a.method).cmp(&(b.identity, b.expression, b.method)));
    for row in &rows {
        for (k, v) in row.gt_error.iter().enumerate() {
            if let Some(v) = v {
                let e = &mut acc.entry(row.method.to_string()).or_default()[k];
                e.0 += f64::from(*v);
                e.1 += 1;
            }
        }
    }
    acc.retain(|_, v| v[0].1 > 0);
    if acc.is_empty() {
        return None;
    }
    let mut body: Vec<Vec<Cell>> = acc
        .iter()
        .map(|(m, v)| {
            let mut row = vec![Cell::Text(m.clone())];
            row.extend(v.iter().map(|(s, n)| number((*n > 0).then(|| s / *n as f64), 5)));
            row
        })
        .collect();
    mark_best(&mut body, &[(1, false), (2, false), (3, false)]);
    Some(Table {
        title: "Ground-truth correspondence error".into(),
        header: vec!["Method".into(), "Overall ↓".into(), "Eye ↓".into(), "Mouth ↓".into()],
        rows: body,
        notes: vec!["Mean per-vertex distance to the ground-truth registered blendshape (head size 1), every expression incl. the neutral.".into()],
    })
}

/// A heat colour for an error in [0, 1] (black, red, yellow, white).
fn heat(e: f32) -> [u8; 3] {
    let t = (e * 4.0).clamp(0.0, 1.0) * 3.0;
    let c = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(t), c(t - 1.0), c(t - 2.0)]
}

/// Per expression a row: target, then per method prediction and error heatmap.
fn contact_sheet(rows: &[&EvalRow], methods: &[String]) -> Result<Vec<u8>, ReportError> {
    let decode =
        |b: &[u8]| image::load_from_memory(b).map(|i| i.to_rgb8()).map_err(|e| ReportError::Image(e.to_string()));
    let expressions: Vec<&str> =
        rows.iter().map(|r| r.expression.as_str()).collect::<BTreeSet<_>>().into_iter().collect();
    let Some(size) =
        rows.iter().find_map(|r| r.thumbnails.as_ref()).map(|t| decode(&t.0)).transpose()?.map(|i| i.width())
    else {
        return Ok(Vec::new());
    };
    let columns = 1 + 2 * methods.len() as u32;
    let mut sheet =
        image::RgbImage::from_pixel(columns * size, expressions.len() as u32 * size, image::Rgb([255, 255, 255]));
    for (y, e) in expressions.iter().enumerate() {
        for (m, method) in methods.iter().enumerate() {
            let Some(row) = rows.iter().find(|r| r.expression == *e && r.method == *method) else { continue };
            let Some((t, p)) = &row.thumbnails else { continue };
            let (t, p) = (decode(t)?, decode(p)?);
            let oy = y as u32 * size;
            if m == 0 {
                image::imageops::replace(&mut sheet, &t, 0, i64::from(oy));
            }
            let ox = (1 + 2 * m as u32) * size;
            image::imageops::replace(&mut sheet, &p, i64::from(ox), i64::from(oy));
            for (x, yy, px) in p.enumerate_pixels() {
                let q = t.get_pixel(x, yy);
                let e = (0..3).map(|c| (f32::from(px[c]) - f32::from(q[c])).abs() / 255.0).sum::<f32>() / 3.0;
                sheet.put_pixel(ox + size + x, oy + yy, image::Rgb(heat(e)));
            }
        }
    }
    let mut bytes = Vec::new();
    image::DynamicImage::ImageRgb8(sheet)
        .write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| ReportError::Image(e.to_string()))?;
    Ok(bytes)
}

/// Identities a learned method was trained on (`register`'s `trained_on`): no table may
/// score a model on its own training heads, so they are left out of every table.
fn training_identities(register: &[RecordBatch]) -> BTreeSet<String> {
    let rows = crate::register::read_scores(register).unwrap_or_default();
    rows.iter().filter(|r| r.trained_on == Some(true)).map(|r| r.identity.to_string()).collect()
}

/// `batches` without the rows of `identities`.
fn without(batches: &[RecordBatch], identities: &BTreeSet<String>) -> Result<Vec<RecordBatch>, StageError> {
    if identities.is_empty() {
        return Ok(batches.to_vec());
    }
    let mut out = Vec::new();
    for b in batches {
        let ids = column::<StringArray>(b, rhpipe_engine::IDENTITY_COLUMN)?;
        let keep: arrow::array::BooleanArray =
            (0..b.num_rows()).map(|i| Some(!identities.contains(ids.value(i)))).collect();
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

/// A sweep's variants side by side (the paper's ablation tables): Table 1 with a `Variant`
/// column, the best value per column over every row in bold. `variants` are (label,
/// that variant's `evaluate` output); they must share one protocol.
pub fn ablation(
    variants: &[(String, Vec<RecordBatch>)],
    config: &ReportConfig,
) -> Result<Vec<(String, Vec<u8>)>, StageError> {
    let mut header = Vec::new();
    let mut body = Vec::new();
    let mut first_protocol: Option<(String, String)> = None;
    let mut notes = Vec::new();
    for (label, evaluate) in variants {
        let (rows, protocol, lpips_status) = read_rows(evaluate)?;
        let rows: Vec<EvalRow> = rows.into_iter().filter(EvalRow::is_scored).collect();
        match &first_protocol {
            None => first_protocol = Some((label.clone(), protocol.clone())),
            Some((first, p)) if *p != protocol => {
                let (a, b): (serde_json::Value, serde_json::Value) =
                    (serde_json::from_str(p).unwrap_or_default(), serde_json::from_str(&protocol).unwrap_or_default());
                let field = a
                    .as_object()
                    .into_iter()
                    .flatten()
                    .find(|(k, v)| b.get(*k) != Some(*v))
                    .map(|(k, _)| k.clone())
                    .unwrap_or_default();
                return Err(ReportError::MixedProtocols {
                    field: field.clone(),
                    a: format!("{} ({first})", a.get(&field).map(|v| v.to_string()).unwrap_or_default()),
                    b: format!("{} ({label})", b.get(&field).map(|v| v.to_string()).unwrap_or_default()),
                }
                .into());
            }
            _ => {}
        }
        let keys: Vec<(Option<String>, String)> = methods_of(&rows).into_iter().map(|m| (None, m)).collect();
        let table = metric_table("", &rows, &keys, config, &lpips_status);
        header = std::iter::once("Variant".to_string()).chain(table.header).collect();
        body.extend(
            table.rows.into_iter().map(|r| std::iter::once(Cell::Text(label.clone())).chain(r).collect::<Vec<_>>()),
        );
        notes = table.notes;
    }
    for row in &mut body {
        for c in row.iter_mut() {
            if let Cell::Number { best, .. } = c {
                *best = false;
            }
        }
    }
    let mut best: Vec<(usize, bool)> = METRICS.iter().enumerate().map(|(k, m)| (2 + k, m.higher_is_better)).collect();
    if config.runtime {
        best.push((2 + METRICS.len(), false));
    }
    mark_best(&mut body, &best);
    let table = Table { title: "Ablation: the sweep's variants".into(), header, rows: body, notes };
    Ok(vec![
        ("ablation.csv".into(), table.csv().into_bytes()),
        ("ablation.md".into(), table.markdown().into_bytes()),
        ("ablation.tex".into(), table.latex().into_bytes()),
    ])
}

/// Writes the report's files under `out` (each atomically); returns the index path.
pub fn publish(output: &[RecordBatch], out: &Path) -> Result<PathBuf, String> {
    for b in output {
        let paths = column::<StringArray>(b, "path").map_err(|e| e.to_string())?;
        let bytes = column::<BinaryArray>(b, "bytes").map_err(|e| e.to_string())?;
        for i in 0..b.num_rows() {
            // Paths hold identities (`sheets/<identity>.png`): never let one leave `out`.
            let path = rhpipe_engine::names::join_under(out, paths.value(i))?;
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            }
            if std::fs::read(&path).ok().as_deref() != Some(bytes.value(i)) {
                rhpipe_engine::store::write_atomic(&path, bytes.value(i)).map_err(|e| e.to_string())?;
            }
        }
    }
    Ok(out.join("index.html"))
}

impl Stage for Report {
    type Config = ReportConfig;
    const NAME: &'static str = "report";
    const CODE_VERSION: u32 = 2;
    const HAS_SUMMARY: bool = true;
    const UPSTREAM: &'static [&'static str] = &["evaluate", "register"];
    /// `register`'s scores only: its meshes would be 360 MB per 64 identities.
    const UPSTREAM_COLUMNS: &'static [(&'static str, &'static [&'static str])] =
        &[("register", crate::register::SCORE_COLUMNS)];
    const KIND: StageKind = StageKind::Global;

    fn output_schema(&self) -> SchemaRef {
        output_schema()
    }

    fn run_shard(&self, ctx: &ShardContext, config: &ReportConfig, _items: &[Item]) -> Result<ShardOutput, StageError> {
        let files = build(ctx.upstream("evaluate")?, ctx.upstream("register")?, config)?;
        let columns: Vec<ArrayRef> = vec![
            table::strings(files.iter().map(|(p, _)| Some(p.as_str()))),
            table::binaries(files.iter().map(|(_, b)| Some(b.as_slice())))?,
        ];
        Ok(ShardOutput { table: table::batch(output_schema(), columns)?, rejections: Vec::new() })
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

#[cfg(test)]
mod amplitude_tests {
    use super::amplitude_percents;

    #[test]
    fn depth_rgb_and_composite_percentages() {
        // A_target / A_pred: depth 0.2 / 0.15 (75%), RGB 0.1 / 0.12 (120%): composite 97.5%.
        let [depth, rgb, composite] = amplitude_percents(Some((0.2, 0.15)), Some((0.1, 0.12)));
        assert!(
            (depth.unwrap() - 75.0).abs() < 1e-9
                && (rgb.unwrap() - 120.0).abs() < 1e-9
                && (composite.unwrap() - 97.5).abs() < 1e-9
        );
        // No RGB amplitude: no composite; a zero target: no percentage.
        assert_eq!(amplitude_percents(Some((0.2, 0.1)), None)[2], None);
        assert_eq!(amplitude_percents(Some((0.0, 0.1)), None)[0], None);
    }
}

#[cfg(test)]
mod publish_tests {
    use super::*;

    #[test]
    fn a_report_path_never_leaves_the_output_folder() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("report");
        let batch = |path: &str| {
            let columns: Vec<ArrayRef> = vec![
                table::strings(std::iter::once(Some(path))),
                table::binaries(std::iter::once(Some(b"x".as_slice()))).unwrap(),
            ];
            table::batch(output_schema(), columns).unwrap()
        };
        assert!(publish(&[batch("sheets/id000.png")], &out).is_ok());
        assert!(out.join("sheets/id000.png").is_file());
        let err = publish(&[batch("sheets/../../../evil003.png")], &out).unwrap_err();
        assert!(err.contains("would leave"), "{err}");
        assert!(!dir.path().join("evil003.png").exists() && !dir.path().parent().unwrap().join("evil003.png").exists());
    }
}
