//! Cache keys and freshness of every stage, computed without running anything.

use crate::cache_key::{CacheKey, KeyHasher, KEY_ALGORITHM_VERSION};
use crate::store::{KeyInfo, FORMAT_VERSION};
use std::collections::BTreeMap;
use std::fmt;

/// Where a stage stands for the current config.
#[derive(Debug, Clone, PartialEq)]
pub enum Freshness {
    /// Every shard of the current key is cached.
    Fresh,
    /// Some shards of the current key are cached (an interrupted or per-shard run).
    Partial { done: usize, total: usize },
    /// An earlier run exists under another key; the causes say what changed.
    Stale(Vec<StaleCause>),
    /// Never computed.
    Missing,
    /// Shards of the current key whose files no longer match their completion records
    /// (`shard: problem`); the next run recomputes them.
    Corrupt(Vec<String>),
}

impl Freshness {
    pub fn is_fresh(&self) -> bool {
        matches!(self, Freshness::Fresh)
    }
    pub fn label(&self) -> &'static str {
        match self {
            Freshness::Fresh => "fresh",
            Freshness::Partial { .. } => "partial",
            Freshness::Stale(_) => "stale",
            Freshness::Missing => "missing",
            Freshness::Corrupt(_) => "corrupt",
        }
    }
}

impl fmt::Display for Freshness {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Freshness::Fresh => write!(f, "fresh"),
            Freshness::Missing => write!(f, "missing"),
            Freshness::Partial { done, total } => write!(f, "partial ({done}/{total} shards)"),
            Freshness::Corrupt(problems) => write!(f, "corrupt ({})", problems.join("; ")),
            Freshness::Stale(causes) => {
                let text: Vec<String> = causes.iter().map(ToString::to_string).collect();
                write!(f, "stale ({})", text.join("; "))
            }
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum StaleCause {
    Code { cached: u32, current: u32 },
    Params(Vec<String>),
    Input { changed: Vec<String>, added: Vec<String>, removed: Vec<String> },
    Upstream(Vec<String>),
    KeyAlgorithm,
}

impl fmt::Display for StaleCause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StaleCause::Code { cached, current } => write!(f, "code: version {cached} -> {current}"),
            StaleCause::Params(keys) => write!(f, "params: {}", keys.join(", ")),
            StaleCause::Input { changed, added, removed } => {
                let mut parts = Vec::new();
                for (label, files) in [("changed", changed), ("added", added), ("removed", removed)] {
                    if !files.is_empty() {
                        let shown: Vec<&str> = files.iter().take(3).map(String::as_str).collect();
                        let more =
                            if files.len() > 3 { format!(" and {} more", files.len() - 3) } else { String::new() };
                        parts.push(format!("{label} {}{more}", shown.join(", ")));
                    }
                }
                write!(f, "input: {}", parts.join("; "))
            }
            StaleCause::Upstream(names) => write!(f, "upstream: {} changed", names.join(", ")),
            StaleCause::KeyAlgorithm => write!(f, "cache-key algorithm changed"),
        }
    }
}

/// The cache key of a stage for a [`KeyInfo`].
pub fn compute_key(info: &KeyInfo, params: &serde_yaml::Value) -> String {
    let mut hasher = KeyHasher::default();
    info.stage.cache_key(&mut hasher);
    info.code_version.cache_key(&mut hasher);
    FORMAT_VERSION.cache_key(&mut hasher);
    params.cache_key(&mut hasher);
    let upstream: Vec<(&String, &String)> = info.upstream.iter().collect();
    hasher.write_seq_len(upstream.len());
    for (name, key) in upstream {
        (name, key).cache_key(&mut hasher);
    }
    hasher.write_seq_len(info.inputs.len());
    for (path, sha) in &info.inputs {
        (path, sha).cache_key(&mut hasher);
    }
    hasher.finish()
}

/// Why `current` differs from `cached`, most fundamental cause first.
pub fn stale_causes(cached: &KeyInfo, current: &KeyInfo) -> Vec<StaleCause> {
    let mut causes = Vec::new();
    if cached.key_algorithm != current.key_algorithm || cached.key_algorithm != KEY_ALGORITHM_VERSION {
        causes.push(StaleCause::KeyAlgorithm);
    }
    if cached.code_version != current.code_version {
        causes.push(StaleCause::Code { cached: cached.code_version, current: current.code_version });
    }
    let mut changed_params = Vec::new();
    diff_json("", &cached.params, &current.params, &mut changed_params);
    if !changed_params.is_empty() {
        causes.push(StaleCause::Params(changed_params));
    }
    let (changed, added, removed) = diff_maps(&cached.inputs, &current.inputs);
    if !(changed.is_empty() && added.is_empty() && removed.is_empty()) {
        causes.push(StaleCause::Input { changed, added, removed });
    }
    let (changed, added, removed) = diff_maps(&cached.upstream, &current.upstream);
    let upstream: Vec<String> = changed.into_iter().chain(added).chain(removed).collect();
    if !upstream.is_empty() {
        causes.push(StaleCause::Upstream(upstream));
    }
    causes
}

fn diff_maps(
    old: &BTreeMap<String, String>,
    new: &BTreeMap<String, String>,
) -> (Vec<String>, Vec<String>, Vec<String>) {
    let changed = new.iter().filter(|(k, v)| old.get(*k).is_some_and(|o| o != *v)).map(|(k, _)| k.clone()).collect();
    let added = new.keys().filter(|k| !old.contains_key(*k)).cloned().collect();
    let removed = old.keys().filter(|k| !new.contains_key(*k)).cloned().collect();
    (changed, added, removed)
}

fn diff_json(prefix: &str, old: &serde_json::Value, new: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (old, new) {
        (Value::Object(a), Value::Object(b)) => {
            let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            for key in keys {
                let path = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
                match (a.get(key), b.get(key)) {
                    (Some(x), Some(y)) => diff_json(&path, x, y, out),
                    _ => out.push(path),
                }
            }
        }
        (a, b) if a != b => out.push(format!("{prefix} ({} -> {})", compact(a), compact(b))),
        _ => {}
    }
}

fn compact(value: &serde_json::Value) -> String {
    let text = value.to_string();
    if text.len() > 40 {
        format!("{}...", &text[..text.char_indices().nth(37).map(|(i, _)| i).unwrap_or(text.len())])
    } else {
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(params: &str, inputs: &[(&str, &str)], upstream: &[(&str, &str)]) -> (KeyInfo, serde_yaml::Value) {
        let yaml: serde_yaml::Value = serde_yaml::from_str(params).unwrap();
        let info = KeyInfo {
            stage: "ingest".into(),
            code_version: 1,
            params: serde_json::to_value(&yaml).unwrap(),
            upstream: upstream.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect(),
            inputs: inputs.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect(),
            key_algorithm: KEY_ALGORITHM_VERSION,
        };
        (info, yaml)
    }

    #[test]
    fn key_ignores_param_order_and_tracks_every_part() {
        let (a, pa) = info("{ingest: {decode: true, root: x}}", &[("f", "1")], &[]);
        let (b, pb) = info("{ingest: {root: x, decode: true}}", &[("f", "1")], &[]);
        assert_eq!(compute_key(&a, &pa), compute_key(&b, &pb));
        let (c, pc) = info("{ingest: {root: x, decode: false}}", &[("f", "1")], &[]);
        let (d, pd) = info("{ingest: {root: x, decode: true}}", &[("f", "2")], &[]);
        let (e, pe) = info("{ingest: {root: x, decode: true}}", &[("f", "1")], &[("up", "k")]);
        let mut f = a.clone();
        f.code_version = 2;
        let keys = [
            compute_key(&a, &pa),
            compute_key(&c, &pc),
            compute_key(&d, &pd),
            compute_key(&e, &pe),
            compute_key(&f, &pa),
        ];
        let unique: std::collections::BTreeSet<_> = keys.iter().collect();
        assert_eq!(unique.len(), keys.len());
    }

    #[test]
    fn causes_name_what_changed() {
        let (a, _) = info("{ingest: {decode: true, root: x}}", &[("f", "1"), ("g", "1")], &[("up", "k1")]);
        let (mut b, _) = info("{ingest: {decode: false, root: x}}", &[("f", "2"), ("h", "1")], &[("up", "k2")]);
        b.code_version = 3;
        let causes = stale_causes(&a, &b);
        assert_eq!(
            causes,
            vec![
                StaleCause::Code { cached: 1, current: 3 },
                StaleCause::Params(vec!["ingest.decode (true -> false)".into()]),
                StaleCause::Input { changed: vec!["f".into()], added: vec!["h".into()], removed: vec!["g".into()] },
                StaleCause::Upstream(vec!["up".into()]),
            ]
        );
        assert!(stale_causes(&a, &a).is_empty());
    }
}
