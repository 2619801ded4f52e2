//! Annotation files (CSV with a header, JSONL, Parquet; the module docs of `filter` list
//! the columns) read into votes, and the rows that are not valid votes.

use super::FilterError;
use rhpipe_engine::arrow::array::{Array, Int64Array, StringArray};
use std::path::Path;

/// One vote as read.
#[derive(Debug, Clone, PartialEq)]
pub struct Vote {
    pub identity: String,
    pub expression: String,
    pub target: String,
    pub annotator: String,
    pub verdict: String,
    pub reason: String,
    pub time: i64,
    /// Where it was read: `file:line` (CSV, JSONL) or `file:row N` (Parquet).
    pub origin: String,
}

/// A row that is not a valid vote (a field missing, an unknown verdict or target, a time
/// that is not an integer). It is never counted: the item it names is rejected
/// (`bad_annotation`), because its decision would rest on a vote nobody can read.
#[derive(Debug, Clone, PartialEq)]
pub struct BadRow {
    pub origin: String,
    pub identity: String,
    pub expression: String,
    pub problem: String,
}

/// What an annotation file holds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Annotations {
    pub votes: Vec<Vote>,
    pub bad: Vec<BadRow>,
}

impl Annotations {
    fn push(&mut self, origin: String, fields: [String; 6], time: Result<i64, String>) {
        let [identity, expression, target, annotator, verdict, reason] = fields;
        let missing: Vec<&str> =
            [("identity", &identity), ("target", &target), ("annotator", &annotator), ("verdict", &verdict)]
                .iter()
                .filter(|(_, v)| v.is_empty())
                .map(|(name, _)| *name)
                .collect();
        let problem = if !missing.is_empty() {
            Some(format!("missing field(s) {}", missing.join(", ")))
        } else if !VERDICTS.contains(&verdict.as_str()) {
            Some(format!("unknown verdict `{verdict}` (expected {})", VERDICTS.join(", ")))
        } else if !TARGETS.contains(&target.as_str()) {
            Some(format!("unknown target `{target}` (expected {})", TARGETS.join(", ")))
        } else {
            time.as_ref().err().cloned()
        };
        match (problem, time) {
            (None, Ok(time)) => {
                self.votes.push(Vote { identity, expression, target, annotator, verdict, reason, time, origin })
            }
            (problem, _) => {
                self.bad.push(BadRow { origin, identity, expression, problem: problem.unwrap_or_default() })
            }
        }
    }
}

const VERDICTS: [&str; 3] = ["accept", "reject", "unsure"];
const TARGETS: [&str; 2] = ["image", "mesh"];
const FIELDS: [&str; 6] = ["identity", "expression", "target", "annotator", "verdict", "reason"];

fn read_csv(path: &Path) -> Result<Annotations, FilterError> {
    let bad = |message: String| FilterError::Annotations { path: path.to_path_buf(), message };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines.next().ok_or_else(|| bad("empty file".into()))?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let index = |name: &str| names.iter().position(|n| *n == name);
    let required = ["identity", "expression", "target", "annotator", "verdict"];
    for name in required {
        if index(name).is_none() {
            return Err(bad(format!("missing column `{name}` (header: {header})")));
        }
    }
    let mut out = Annotations::default();
    for (line_no, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let get = |name: &str| {
            index(name).and_then(|i| fields.get(i)).map(|s| s.trim_matches('"').to_string()).unwrap_or_default()
        };
        let time = get("time");
        let time =
            if time.is_empty() { Ok(0) } else { time.parse().map_err(|_| format!("time `{time}` is not an integer")) };
        out.push(format!("{}:{}", path.display(), line_no + 1), FIELDS.map(get), time);
    }
    Ok(out)
}

fn read_jsonl(path: &Path) -> Result<Annotations, FilterError> {
    let bad = |message: String| FilterError::Annotations { path: path.to_path_buf(), message };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let mut out = Annotations::default();
    for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let origin = format!("{}:{}", path.display(), n + 1);
        let v: serde_json::Value = match serde_json::from_str(line) {
            Ok(v) => v,
            Err(e) => {
                out.bad.push(BadRow {
                    origin,
                    identity: String::new(),
                    expression: String::new(),
                    problem: format!("not a JSON object: {e}"),
                });
                continue;
            }
        };
        let s = |k: &str| v.get(k).and_then(|x| x.as_str()).unwrap_or_default().to_string();
        let time = match v.get("time") {
            None | Some(serde_json::Value::Null) => Ok(0),
            Some(t) => t.as_i64().ok_or_else(|| format!("time `{t}` is not an integer")),
        };
        out.push(origin, FIELDS.map(s), time);
    }
    Ok(out)
}

fn read_parquet(path: &Path) -> Result<Annotations, FilterError> {
    let bad = |message: String| FilterError::Annotations { path: path.to_path_buf(), message };
    let batches = rhpipe_engine::store::read_parquet(path).map_err(|e| bad(e.to_string()))?;
    let mut out = Annotations::default();
    let mut row = 0;
    for b in &batches {
        let text = |name: &str| b.column_by_name(name).and_then(|c| c.as_any().downcast_ref::<StringArray>().cloned());
        let cols: Vec<Option<StringArray>> = FIELDS.iter().map(|n| text(n)).collect();
        if cols[..5].iter().any(Option::is_none) {
            return Err(bad("needs utf8 columns identity, expression, target, annotator, verdict".into()));
        }
        let times = b.column_by_name("time").and_then(|c| c.as_any().downcast_ref::<Int64Array>().cloned());
        let value = |c: &Option<StringArray>, i: usize| {
            c.as_ref().filter(|a| a.is_valid(i)).map(|a| a.value(i).to_string()).unwrap_or_default()
        };
        for i in 0..b.num_rows() {
            row += 1;
            let fields: [String; 6] = std::array::from_fn(|k| value(&cols[k], i));
            let time = times.as_ref().filter(|t| t.is_valid(i)).map(|t| t.value(i)).unwrap_or(0);
            out.push(format!("{}:row {row}", path.display()), fields, Ok(time));
        }
    }
    Ok(out)
}

pub fn read_annotations(path: &Path) -> Result<Annotations, FilterError> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => read_csv(path),
        Some("jsonl") => read_jsonl(path),
        Some("parquet") => read_parquet(path),
        _ => Err(FilterError::Annotations {
            path: path.to_path_buf(),
            message: "expected a .csv, .jsonl or .parquet file".into(),
        }),
    }
}
