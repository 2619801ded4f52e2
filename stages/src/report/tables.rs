//! The paper's tables from evaluate's and register's rows: Table 1, per expression, local amplitude, ground truth, and a sweep's ablation table.

use super::*;

/// A column of a table: header, whether higher is better, decimals.
/// In `evaluate::METRIC_COLUMNS` order.
pub(super) struct Metric {
    pub(super) header: &'static str,
    pub(super) higher_is_better: bool,
    pub(super) decimals: usize,
}

pub(super) const METRICS: [Metric; 7] = [
    Metric { header: "PSNR ↑", higher_is_better: true, decimals: 4 },
    Metric { header: "SSIM ↑", higher_is_better: true, decimals: 4 },
    Metric { header: "LPIPS ↓", higher_is_better: false, decimals: 4 },
    Metric { header: "CD ↓", higher_is_better: false, decimals: 5 },
    Metric { header: "D-Err. ↓", higher_is_better: false, decimals: 5 },
    Metric { header: "N-Cons. ↑", higher_is_better: true, decimals: 4 },
    Metric { header: "Sil. IoU ↑", higher_is_better: true, decimals: 4 },
];

pub(super) fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for v in values {
        sum += v?;
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

pub(super) fn methods_of(rows: &[EvalRow]) -> Vec<String> {
    rows.iter().map(|r| r.method.clone()).collect::<BTreeSet<_>>().into_iter().collect()
}

/// The runtime per method: the mean over identities of the set's time.
pub(super) fn runtime(rows: &[&EvalRow]) -> Option<f64> {
    let per_identity: BTreeMap<&str, f64> = rows.iter().map(|r| (r.identity.as_str(), r.seconds)).collect();
    mean(per_identity.values().map(|s| Some(*s)))
}

pub(super) fn metric_table(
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
    let mut notes = vec![format!(
        "Means over the evaluation views, then over the (identity, expression) items; PSNR is at most {} dB per view (identical renders; piq's convention).",
        rhpipe_metrics::PSNR_CEILING_DB
    )];
    if !lpips_status.starts_with("ok") {
        notes.push(format!("LPIPS {lpips_status}."));
    }
    Table { title: title.into(), header, rows: body, notes }
}

/// `100 A_pred / A_target` for depth and RGB, and the composite: their mean.
pub(super) fn amplitude_percents(depth: Option<(f64, f64)>, rgb: Option<(f64, f64)>) -> [Option<f64>; 3] {
    let pct = |ratio: Option<(f64, f64)>| ratio.and_then(|(t, p)| (t > 0.0).then(|| 100.0 * p / t));
    let (d, r) = (pct(depth), pct(rgb));
    [d, r, d.zip(r).map(|(a, b)| (a + b) / 2.0)]
}

pub(super) fn amplitude_table(rows: &[EvalRow], config: &ReportConfig) -> Table {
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

pub(super) fn ground_truth_table(register: &[RecordBatch]) -> Option<Table> {
    let mut acc: BTreeMap<String, [(f64, usize); 3]> = BTreeMap::new();
    let mut rows = crate::register::Score::read(register).ok()?;
    rows.sort_by(|a, b| (a.identity, a.expression, a.method).cmp(&(b.identity, b.expression, b.method)));
    for row in &rows {
        for (k, v) in row.gt_errors().iter().enumerate() {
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

/// A sweep's variants side by side (the paper's ablation tables): Table 1 with a `Variant`
/// column, the best value per column over every row in bold. `variants` are (label,
/// that variant's `evaluate` output); they must share one protocol.
pub fn ablation(
    variants: &[(String, Vec<RecordBatch>)],
    config: &ReportConfig,
) -> Result<Vec<(String, Vec<u8>)>, StageError> {
    let mut header = Vec::new();
    let mut body = Vec::new();
    let mut first_protocol: Option<(String, serde_json::Value)> = None;
    let mut notes = Vec::new();
    for (label, evaluate) in variants {
        let (rows, protocol, lpips_status) = read_rows(evaluate)?;
        let rows: Vec<EvalRow> = rows.into_iter().filter(EvalRow::is_scored).collect();
        let protocol: serde_json::Value = serde_json::from_str(&protocol).unwrap_or_default();
        match &first_protocol {
            None => first_protocol = Some((label.clone(), protocol)),
            Some((first, p)) => check_same_protocol((p, first), (&protocol, label))?,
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
