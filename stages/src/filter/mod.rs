//! Stage `filter`: applies annotators' verdicts to the imported items.
//!
//! Annotation files (CSV with a header, JSONL, or Parquet) have the columns `identity`,
//! `expression` (empty: the whole identity), `target` (`image` or `mesh`), `annotator`,
//! `verdict` (`accept`, `reject`, `unsure`), `reason`, `time` (any sortable integer, e.g.
//! Unix seconds). A repeated vote of one annotator on the same item and target is resolved
//! by the latest `time` and reported in `conflicts`. `unsure` votes are counted but never
//! decide. Per target, the policy decides from the accept/reject counts; an item is accepted
//! when every annotated target accepts it; items nobody voted on get `unannotated`.
//!
//! Output schema (one row per accepted identity x expression; rejected ones are in the
//! `rejections` table with the rule that rejected them):
//!
//! | column | type | meaning |
//! |---|---|---|
//! | identity, expression | utf8 | the item |
//! | decision | utf8 | `accept` |
//! | rule | utf8 | what decided, e.g. `image: majority 3-0; mesh: no votes` |
//! | image_accept, image_reject, image_unsure | uint32 | votes on the image |
//! | mesh_accept, mesh_reject, mesh_unsure | uint32 | votes on the mesh |
//! | annotators | utf8 | who voted, sorted, comma-separated |
//! | conflicts | utf8 | repeat votes resolved by time (`ann_b: reject -> accept`), `; `-separated |

use crate::import::Import;
use crate::rejection_codes::RejectionCode as Code;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::{Item, Rejection, RunContext, ShardContext, ShardOutput, Stage, StageError};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

mod annotations;
pub use annotations::{read_annotations, Annotations, BadRow, Vote};

/// `filter:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterConfig {
    /// Annotation files (`.csv`, `.jsonl`, `.parquet`).
    pub annotations: Vec<PathBuf>,
    /// How an item's votes decide: `majority` (more accepts than rejects), `unanimous`,
    /// `any_reject`, `min_votes`.
    pub policy: Policy,
    /// `majority`: the decision when accepts and rejects tie.
    pub tie: Decision,
    /// `min_votes`: accept with at least this many accept votes (and no reject).
    pub min_votes: u32,
    /// The decision for an item nobody voted on.
    pub unannotated: Decision,
    /// Drop an identity that lost any vocabulary expression (the neutral is always required).
    pub require_complete: bool,
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            annotations: Vec::new(),
            policy: Policy::Majority,
            tie: Decision::Reject,
            min_votes: 2,
            unannotated: Decision::Accept,
            require_complete: true,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    /// More accepts than rejects (ties: `tie`).
    Majority,
    /// Every non-unsure vote accepts.
    Unanimous,
    /// Any reject rejects.
    AnyReject,
    /// At least `min_votes` accepts and no reject.
    MinVotes,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Decision {
    Accept,
    Reject,
}

#[derive(Debug, thiserror::Error)]
pub enum FilterError {
    #[error("{path}: {message}")]
    Annotations { path: PathBuf, message: String },
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    pub accept: u32,
    pub reject: u32,
    pub unsure: u32,
}

/// The decision of `policy` on one target's counts; `None` when nobody voted.
pub fn decide(config: &FilterConfig, counts: Counts) -> Option<(Decision, String)> {
    let Counts { accept, reject, unsure } = counts;
    if accept + reject + unsure == 0 {
        return None;
    }
    let (decision, rule) = match config.policy {
        Policy::Majority if accept > reject => (Decision::Accept, format!("majority {accept}-{reject}")),
        Policy::Majority if reject > accept => (Decision::Reject, format!("majority {reject}-{accept} reject")),
        Policy::Majority => (config.tie, format!("majority tie {accept}-{reject} -> {:?}", config.tie).to_lowercase()),
        Policy::Unanimous if reject == 0 && accept > 0 => (Decision::Accept, format!("unanimous {accept} accept")),
        Policy::Unanimous => (Decision::Reject, format!("not unanimous ({accept} accept, {reject} reject)")),
        Policy::AnyReject if reject > 0 => (Decision::Reject, format!("{reject} reject(s)")),
        Policy::AnyReject => (Decision::Accept, "no reject".to_string()),
        Policy::MinVotes if accept >= config.min_votes && reject == 0 => {
            (Decision::Accept, format!("{accept} >= {} accepts", config.min_votes))
        }
        Policy::MinVotes => {
            (Decision::Reject, format!("{accept} accepts, {reject} rejects (need {} and none)", config.min_votes))
        }
    };
    Some((decision, if unsure > 0 { format!("{rule}, {unsure} unsure") } else { rule }))
}

pub struct Filter;

/// The outcome for one item.
#[derive(Debug, Clone, PartialEq)]
pub struct ItemDecision {
    pub decision: Decision,
    pub rule: String,
    pub image: Counts,
    pub mesh: Counts,
    pub annotators: Vec<String>,
    pub conflicts: Vec<String>,
}

/// Applies the votes (already resolved per annotator) of one item.
pub fn decide_item(config: &FilterConfig, votes: &[&Vote]) -> ItemDecision {
    // Latest vote per (target, annotator); earlier differing ones are conflicts.
    let mut latest: BTreeMap<(String, String), &Vote> = BTreeMap::new();
    let mut conflicts = Vec::new();
    let mut sorted: Vec<&&Vote> = votes.iter().collect();
    sorted.sort_by_key(|v| (v.time, v.annotator.clone()));
    for vote in sorted {
        if let Some(previous) = latest.insert((vote.target.clone(), vote.annotator.clone()), vote) {
            if previous.verdict != vote.verdict {
                conflicts
                    .push(format!("{} ({}): {} -> {}", vote.annotator, vote.target, previous.verdict, vote.verdict));
            }
        }
    }
    let mut counts: BTreeMap<&str, Counts> = BTreeMap::new();
    for ((target, _), vote) in &latest {
        let c = counts.entry(target.as_str()).or_default();
        match vote.verdict.as_str() {
            "accept" => c.accept += 1,
            "reject" => c.reject += 1,
            _ => c.unsure += 1,
        }
    }
    let mut rules = Vec::new();
    let mut decision = Decision::Accept;
    let mut any_vote = false;
    for target in ["image", "mesh"] {
        match decide(config, counts.get(target).copied().unwrap_or_default()) {
            Some((d, rule)) => {
                any_vote = true;
                if d == Decision::Reject {
                    decision = Decision::Reject;
                }
                rules.push(format!("{target}: {rule}"));
            }
            None => rules.push(format!("{target}: no votes")),
        }
    }
    if !any_vote {
        decision = config.unannotated;
        rules = vec![format!("unannotated -> {:?}", config.unannotated).to_lowercase()];
    }
    let annotators: BTreeSet<String> = latest.keys().map(|(_, a)| a.clone()).collect();
    ItemDecision {
        decision,
        rule: rules.join("; "),
        image: counts.get("image").copied().unwrap_or_default(),
        mesh: counts.get("mesh").copied().unwrap_or_default(),
        annotators: annotators.into_iter().collect(),
        conflicts,
    }
}

/// The `bad_annotation` rejections of the identities in this shard: the whole identity for a
/// row without an expression, else that expression.
fn bad_row_rejections(bad_rows: &[BadRow], shard_ids: &BTreeSet<&str>) -> Vec<Rejection> {
    bad_rows
        .iter()
        .filter(|r| shard_ids.contains(r.identity.as_str()))
        .map(|r| {
            let message = |scope: String| format!("{}: identity {}{scope}: unusable annotation row ({}); the item is rejected rather than decided without it", r.origin, r.identity, r.problem);
            if r.expression.is_empty() {
                Rejection::identity(&r.identity, Code::BadAnnotation, message(String::new())).with_source(&r.origin)
            } else {
                Rejection::expression(&r.identity, &r.expression, Code::BadAnnotation, message(format!(", expression {}", r.expression))).with_source(&r.origin)
            }
        })
        .collect()
}

crate::table_row! {
    /// A row of `filter`'s table (the module's schema): an accepted item and why.
    pub struct Accepted<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        /// `accept` (rejected items are the stage's rejections).
        pub decision: &'a str,
        pub rule: &'a str,
        pub image_accept: u32,
        pub image_reject: u32,
        pub image_unsure: u32,
        pub mesh_accept: u32,
        pub mesh_reject: u32,
        pub mesh_unsure: u32,
        /// The annotators who voted, comma-separated.
        pub annotators: &'a str,
        /// Their disagreements, `; `-separated.
        pub conflicts: &'a str,
    }
}

impl Stage for Filter {
    type Config = FilterConfig;
    const NAME: &'static str = "filter";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &[Import::NAME];
    /// Only the items (identity, expression): the decisions come from the annotations, and
    /// `import`'s meshes are ~1 MB a row.
    const UPSTREAM_COLUMNS: &'static [(&'static str, &'static [&'static str])] =
        &[(Import::NAME, &[rhpipe_engine::IDENTITY_COLUMN, rhpipe_engine::EXPRESSION_COLUMN])];
    const GLOBAL_PARAMS: &'static [&'static str] = &["vocabulary"];

    fn output_schema(&self) -> SchemaRef {
        Accepted::schema()
    }

    fn input_files(&self, _ctx: &RunContext, config: &FilterConfig) -> Result<Vec<PathBuf>, StageError> {
        Ok(config.annotations.clone())
    }

    fn run_shard(&self, ctx: &ShardContext, config: &FilterConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let mut votes = Vec::new();
        let mut bad_rows = Vec::new();
        for path in &config.annotations {
            let read = read_annotations(path)?;
            votes.extend(read.votes);
            bad_rows.extend(read.bad);
        }
        let shard_ids: BTreeSet<&str> = items.iter().map(|i| i.identity.as_str()).collect();
        let mut rejections = bad_row_rejections(&bad_rows, &shard_ids);
        if ctx.shard.index == 0 {
            for row in bad_rows.iter().filter(|r| r.identity.is_empty()) {
                tracing::warn!("{}: annotation row ignored: {} (it names no identity)", row.origin, row.problem);
            }
        }
        let mut by_identity: BTreeMap<&str, Vec<&Vote>> = BTreeMap::new();
        for v in votes.iter().filter(|v| shard_ids.contains(v.identity.as_str())) {
            by_identity.entry(v.identity.as_str()).or_default().push(v);
        }
        let vocabulary = &ctx.run.vocabulary;
        let mut rows: Vec<(String, String, ItemDecision)> = Vec::new();
        for item in items {
            let identity_votes = by_identity.get(item.identity.as_str()).map(Vec::as_slice).unwrap_or(&[]);
            let mut kept = Vec::new();
            for expression in &item.expressions {
                if rejections.iter().any(|r: &Rejection| r.covers(&item.identity, Some(expression))) {
                    continue;
                }
                let votes: Vec<&Vote> = identity_votes
                    .iter()
                    .filter(|v| v.expression.is_empty() || v.expression == *expression)
                    .copied()
                    .collect();
                let d = decide_item(config, &votes);
                if d.decision == Decision::Accept {
                    kept.push(expression.clone());
                    rows.push((item.identity.clone(), expression.clone(), d));
                } else {
                    let reasons: BTreeSet<&str> = votes
                        .iter()
                        .filter(|v| v.verdict == "reject" && !v.reason.is_empty())
                        .map(|v| v.reason.as_str())
                        .collect();
                    rejections.push(Rejection::expression(
                        &item.identity,
                        expression,
                        Code::AnnotatorReject,
                        format!(
                            "identity {}, expression {expression}: rejected by annotators ({}){}",
                            item.identity,
                            d.rule,
                            if reasons.is_empty() {
                                String::new()
                            } else {
                                format!(": {}", reasons.into_iter().collect::<Vec<_>>().join(", "))
                            }
                        ),
                    ));
                }
            }
            let lost: Vec<&String> = vocabulary.expressions.iter().filter(|e| !kept.contains(e)).collect();
            let lost_neutral = lost.iter().any(|e| **e == vocabulary.neutral);
            if !lost.is_empty() && !kept.is_empty() && (config.require_complete || lost_neutral) {
                let why = if lost_neutral { "the neutral is always required" } else { "filter.require_complete=true" };
                rejections.push(Rejection::identity(
                    &item.identity,
                    Code::IncompleteIdentity,
                    format!(
                        "identity {} lost {} ({why})",
                        item.identity,
                        lost.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
            ctx.tick(1);
        }
        let annotators: Vec<String> = rows.iter().map(|(_, _, d)| d.annotators.join(",")).collect();
        let conflicts: Vec<String> = rows.iter().map(|(_, _, d)| d.conflicts.join("; ")).collect();
        let table_rows: Vec<Accepted> = rows
            .iter()
            .zip(annotators.iter().zip(&conflicts))
            .map(|((identity, expression, d), (annotators, conflicts))| Accepted {
                identity,
                expression,
                decision: "accept",
                rule: &d.rule,
                image_accept: d.image.accept,
                image_reject: d.image.reject,
                image_unsure: d.image.unsure,
                mesh_accept: d.mesh.accept,
                mesh_reject: d.mesh.reject,
                mesh_unsure: d.mesh.unsure,
                annotators,
                conflicts,
            })
            .collect();
        Ok(ShardOutput { table: Accepted::write(&table_rows)?, rejections })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhpipe_engine::arrow::array::StringArray;
    use std::path::Path;
    use std::sync::Arc;

    fn vote(annotator: &str, verdict: &str, time: i64) -> Vote {
        Vote {
            identity: "id".into(),
            expression: "e".into(),
            target: "image".into(),
            annotator: annotator.into(),
            verdict: verdict.into(),
            reason: String::new(),
            time,
            origin: String::new(),
        }
    }

    #[test]
    fn policies_on_a_table_of_vote_cases() {
        use Decision::*;
        // (votes as (annotator, verdict)), then the decision for majority (tie=reject),
        // unanimous, any_reject, min_votes(2).
        let cases: &[(&[(&str, &str)], [Decision; 4])] = &[
            (&[("a", "accept"), ("b", "accept"), ("c", "accept")], [Accept, Accept, Accept, Accept]),
            (&[("a", "accept"), ("b", "accept"), ("c", "reject")], [Accept, Reject, Reject, Reject]),
            (&[("a", "accept"), ("b", "reject")], [Reject, Reject, Reject, Reject]),
            (&[("a", "accept"), ("b", "unsure"), ("c", "unsure")], [Accept, Accept, Accept, Reject]),
            (&[("a", "reject"), ("b", "reject"), ("c", "accept")], [Reject, Reject, Reject, Reject]),
            (&[("a", "unsure")], [Reject, Reject, Accept, Reject]),
            (&[], [Accept, Accept, Accept, Accept]),
        ];
        for (votes, expected) in cases {
            for (policy, want) in
                [Policy::Majority, Policy::Unanimous, Policy::AnyReject, Policy::MinVotes].iter().zip(expected)
            {
                let config = FilterConfig { policy: *policy, ..FilterConfig::default() };
                let owned: Vec<Vote> = votes.iter().enumerate().map(|(i, (a, v))| vote(a, v, i as i64)).collect();
                let refs: Vec<&Vote> = owned.iter().collect();
                let got = decide_item(&config, &refs);
                assert_eq!(got.decision, *want, "{policy:?} on {votes:?}: {}", got.rule);
            }
        }
        // Majority ties follow `tie`; unannotated items follow `unannotated`.
        let owned = [vote("a", "accept", 0), vote("b", "reject", 1)];
        let refs: Vec<&Vote> = owned.iter().collect();
        assert_eq!(decide_item(&FilterConfig { tie: Accept, ..FilterConfig::default() }, &refs).decision, Accept);
        assert_eq!(decide_item(&FilterConfig { unannotated: Reject, ..FilterConfig::default() }, &[]).decision, Reject);
    }

    #[test]
    fn csv_jsonl_and_parquet_annotations_read_the_same() {
        use rhpipe_engine::arrow::array::{ArrayRef, Int64Array};
        use rhpipe_engine::arrow::datatypes::{DataType, Field, Schema};
        use rhpipe_engine::arrow::record_batch::RecordBatch;
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("a.csv");
        std::fs::write(&csv, "identity,expression,target,annotator,verdict,reason,time\nid1,,image,ann_a,reject,blurry,5\nid1,frown,mesh,ann_b,accept,,6\n").unwrap();
        let jsonl = dir.path().join("a.jsonl");
        std::fs::write(&jsonl, "{\"identity\":\"id1\",\"expression\":\"\",\"target\":\"image\",\"annotator\":\"ann_a\",\"verdict\":\"reject\",\"reason\":\"blurry\",\"time\":5}\n{\"identity\":\"id1\",\"expression\":\"frown\",\"target\":\"mesh\",\"annotator\":\"ann_b\",\"verdict\":\"accept\",\"reason\":\"\",\"time\":6}\n").unwrap();
        let parquet = dir.path().join("a.parquet");
        let text = |v: [&str; 2]| -> ArrayRef { Arc::new(StringArray::from(v.to_vec())) };
        let names = ["identity", "expression", "target", "annotator", "verdict", "reason"];
        let mut fields: Vec<Field> = names.iter().map(|n| Field::new(*n, DataType::Utf8, false)).collect();
        fields.push(Field::new("time", DataType::Int64, false));
        let columns: Vec<ArrayRef> = vec![
            text(["id1", "id1"]),
            text(["", "frown"]),
            text(["image", "mesh"]),
            text(["ann_a", "ann_b"]),
            text(["reject", "accept"]),
            text(["blurry", ""]),
            Arc::new(Int64Array::from(vec![5, 6])),
        ];
        let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap();
        rhpipe_engine::store::write_parquet_atomic(&parquet, &batch).unwrap();
        let without_origin = |path: &Path| -> Vec<Vote> {
            let read = read_annotations(path).unwrap();
            assert!(read.bad.is_empty(), "{:?}", read.bad);
            read.votes.into_iter().map(|v| Vote { origin: String::new(), ..v }).collect()
        };
        let a = without_origin(&csv);
        assert_eq!(a.len(), 2);
        assert_eq!(a, without_origin(&jsonl));
        assert_eq!(a, without_origin(&parquet));
        assert_eq!(a[0].expression, "");
        assert_eq!(read_annotations(&csv).unwrap().votes[1].origin, format!("{}:3", csv.display()));
        let bad = dir.path().join("b.csv");
        std::fs::write(&bad, "identity,verdict\nid1,accept\n").unwrap();
        assert!(read_annotations(&bad).unwrap_err().to_string().contains("missing column `expression`"));
        assert!(read_annotations(&dir.path().join("x.txt")).is_err());
    }

    #[test]
    fn rows_with_missing_fields_or_unknown_values_are_bad_rows_with_their_line() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("a.csv");
        std::fs::write(
            &csv,
            "identity,expression,target,annotator,verdict,reason,time\nid1,,image,ann_a,accept,,1\nid1,frown,image,,reject,,2\nid2,,image,ann_a,maybe,,3\nid3,,face,ann_a,accept,,4\nid4,,image,ann_a,accept,,soon\n,,image,ann_b,accept,,5\n",
        )
        .unwrap();
        let read = read_annotations(&csv).unwrap();
        assert_eq!(read.votes.len(), 1);
        let problems: Vec<(String, &str)> =
            read.bad.iter().map(|b| (b.origin.rsplit(':').next().unwrap().to_string(), b.problem.as_str())).collect();
        assert_eq!(
            problems,
            vec![
                ("3".to_string(), "missing field(s) annotator"),
                ("4".to_string(), "unknown verdict `maybe` (expected accept, reject, unsure)"),
                ("5".to_string(), "unknown target `face` (expected image, mesh)"),
                ("6".to_string(), "time `soon` is not an integer"),
                ("7".to_string(), "missing field(s) identity"),
            ]
        );
        let ids: BTreeSet<&str> = ["id1", "id2"].into_iter().collect();
        let rejected = bad_row_rejections(&read.bad, &ids);
        assert_eq!(rejected.len(), 2);
        assert!(!rejected[0].whole_identity && rejected[0].expression.as_deref() == Some("frown"));
        assert!(
            rejected[1].whole_identity
                && rejected[1].message.contains("a.csv:4")
                && rejected[1].message.contains("maybe"),
            "{}",
            rejected[1].message
        );
        let jsonl = dir.path().join("a.jsonl");
        std::fs::write(
            &jsonl,
            "{\"identity\":\"id1\",\"target\":\"mesh\",\"annotator\":\"a\",\"verdict\":\"accept\"}\nnot json\n",
        )
        .unwrap();
        let read = read_annotations(&jsonl).unwrap();
        assert_eq!((read.votes.len(), read.bad.len()), (1, 1));
        assert!(read.bad[0].origin.ends_with(":2") && read.bad[0].problem.starts_with("not a JSON object"));
    }

    #[test]
    fn a_repeat_vote_is_resolved_by_the_latest_and_reported() {
        let owned = [vote("a", "reject", 5), vote("a", "accept", 9), vote("b", "accept", 1)];
        let refs: Vec<&Vote> = owned.iter().collect();
        let d = decide_item(&FilterConfig::default(), &refs);
        assert_eq!(d.decision, Decision::Accept);
        assert_eq!(d.image, Counts { accept: 2, reject: 0, unsure: 0 });
        assert_eq!(d.conflicts, vec!["a (image): reject -> accept".to_string()]);
    }
}
