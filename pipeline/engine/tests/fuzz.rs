//! Fuzz targets of the command-line override parser and the manifest loader (property
//! tests, bounded; `PROPTEST_CASES` raises the count): any text gives a parsed override /
//! a merged tree or a `ConfigError` — never a panic — and an override that parses applies
//! or fails with an error, also never a panic.

use proptest::prelude::*;
use rhpipe_engine::overrides::parse_override;
use rhpipe_engine::ConfigTree;

fn defaults() -> ConfigTree {
    ConfigTree::new(serde_yaml::from_str("{cache: c, shards: 2, ingest: {root: x, decode: true, exts: [jpg, png]}, vocabulary: {neutral: a, expressions: [a, b]}}").unwrap())
}

/// Override-like words: optional prefix, dotted key, `=`, a value with lists and quotes.
fn override_word() -> impl Strategy<Value = String> {
    let key =
        prop::collection::vec(prop_oneof!["[a-z_]{1,6}", Just("ingest".to_string()), Just("decode".to_string())], 1..4)
            .prop_map(|p| p.join("."));
    let value = prop_oneof![
        "[ -~]{0,12}",
        Just("[a,[b,c]]".to_string()),
        Just("'q,uo'te".to_string()),
        Just("\"x".to_string()),
        Just("null".to_string()),
        Just("[".to_string())
    ];
    (prop_oneof![Just(""), Just("+"), Just("++"), Just("~")], key, prop::option::of(value)).prop_map(
        |(p, k, v)| match v {
            Some(v) => format!("{p}{k}={v}"),
            None => format!("{p}{k}"),
        },
    )
}

#[path = "common/fixed_seed.rs"]
mod common;
use common::fixed_seed;

proptest! {
    #![proptest_config(fixed_seed(512))]

    #[test]
    fn override_parser_never_panics(text in prop_oneof![override_word(), "[ -~]{0,30}", "\\PC{0,20}"]) {
        if let Ok(parsed) = parse_override(&text) {
            let mut tree = defaults();
            let _ = tree.apply(&parsed);
        }
    }

    #[test]
    fn manifest_loader_never_panics(text in prop_oneof![
        "[ -~\n]{0,80}",
        prop::collection::vec(("[a-z]{1,6}", "[ -~]{0,10}", 0usize..3), 0..8).prop_map(|lines| lines.iter().map(|(k, v, indent)| format!("{}{k}: {v}", "  ".repeat(*indent))).collect::<Vec<_>>().join("\n")),
    ]) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.yaml");
        std::fs::write(&path, &text).unwrap();
        let mut tree = defaults();
        if tree.merge_manifest_file(&path).is_ok() {
            let _ = tree.section::<u32>("shards");
        }
        let _ = ConfigTree::from_file(&path);
    }
}
