//! `docs/config-reference.md` is generated from the config structs: every key of every
//! section with its default (the struct's `Default`, serialized as the engine reads it) and
//! its meaning (the field's doc comment in the source). This test regenerates it and fails
//! when the committed file differs, writing the new text beside the build for pasting — so a
//! config key cannot be added, renamed or re-defaulted without its reference changing, and
//! every key must have a doc comment.

mod support;

use serde_yaml::Value;
use std::path::Path;
use support::repo_root;

/// A config section: its key (empty: the top level), the struct that defines it, the source
/// files its structs live in (nested sections are looked up by field type), its default.
struct Section {
    key: &'static str,
    root: &'static str,
    sources: &'static [&'static str],
    default: Value,
}

fn sections() -> Vec<Section> {
    fn yaml<T: serde::Serialize>(value: T) -> Value {
        serde_yaml::to_value(value).expect("a config serializes")
    }
    use rhpipe_stages::*;
    vec![
        Section {
            key: "",
            root: "EngineConfig",
            sources: &["pipeline/engine/src/registry.rs", "pipeline/engine/src/context.rs"],
            default: yaml(rhpipe_engine::EngineConfig {
                vocabulary: release::vocabulary(),
                ..rhpipe_engine::EngineConfig::default()
            }),
        },
        Section {
            key: "fixture",
            root: "FixtureConfig",
            sources: &["fixture/src/lib.rs"],
            default: yaml(rhpipe_fixture::FixtureConfig::default()),
        },
        Section {
            key: "ingest",
            root: "IngestConfig",
            sources: &["stages/src/ingest.rs"],
            default: yaml(ingest::IngestConfig::default()),
        },
        Section {
            key: "import",
            root: "ImportConfig",
            sources: &["stages/src/import.rs"],
            default: yaml(import::ImportConfig::default()),
        },
        Section {
            key: "filter",
            root: "FilterConfig",
            sources: &["stages/src/filter/mod.rs"],
            default: yaml(filter::FilterConfig::default()),
        },
        Section {
            key: "align",
            root: "AlignConfig",
            sources: &["stages/src/align.rs"],
            default: yaml(align::AlignConfig::default()),
        },
        Section {
            key: "segment",
            root: "SegmentConfig",
            sources: &["stages/src/segment.rs"],
            default: yaml(segment::SegmentConfig::default()),
        },
        Section {
            key: "voxelize",
            root: "VoxelizeConfig",
            sources: &["stages/src/voxelize/mod.rs"],
            default: yaml(voxelize::VoxelizeConfig::default()),
        },
        Section {
            key: "train",
            root: "TrainConfig",
            sources: &["stages/reghead/src/lib.rs", "stages/reghead/src/config.rs"],
            default: yaml(rhpipe_reghead::TrainConfig::default()),
        },
        Section {
            key: "register",
            root: "RegisterConfig",
            sources: &["stages/src/register/config.rs", "stages/motion/src/optim.rs"],
            default: yaml(register::RegisterConfig::default()),
        },
        Section {
            key: "evaluate",
            root: "EvaluateConfig",
            sources: &["stages/src/evaluate/config.rs"],
            default: yaml(evaluate::EvaluateConfig::default()),
        },
        Section {
            key: "report",
            root: "ReportConfig",
            sources: &["stages/src/report/config.rs"],
            default: yaml(report::ReportConfig::default()),
        },
    ]
}

/// A struct field: its name, its type (as written) and its doc comment (lines joined).
struct FieldDoc {
    name: String,
    ty: String,
    doc: String,
}

/// The fields of `pub struct NAME { ... }` in `source`, in order. A doc comment describes
/// the fields that follow it until a blank line or the next doc comment (the sources
/// document groups such as "K and N of the training rig" once).
fn fields_of(source: &str, name: &str) -> Option<Vec<FieldDoc>> {
    let start = source.find(&format!("pub struct {name} {{"))?;
    let mut fields = Vec::new();
    let (mut doc, mut reading_doc) = (String::new(), false);
    for line in source[start..].lines().skip(1) {
        let line = line.trim();
        if line == "}" {
            break;
        }
        if let Some(text) = line.strip_prefix("///") {
            if !reading_doc {
                doc.clear();
            }
            doc = format!("{doc} {}", text.trim()).trim().to_string();
            reading_doc = true;
        } else if let Some(field) = line.strip_prefix("pub ") {
            let (field_name, ty) = field.split_once(':').unwrap_or((field, ""));
            fields.push(FieldDoc {
                name: field_name.trim().into(),
                ty: ty.trim().trim_end_matches(',').into(),
                doc: doc.clone(),
            });
            reading_doc = false;
        } else if line.is_empty() {
            doc.clear();
            reading_doc = false;
        }
    }
    Some(fields)
}

/// A default value as one would write it on the command line.
fn inline(value: &Value) -> String {
    match value {
        Value::Null => "null".into(),
        Value::Bool(b) => b.to_string(),
        Value::Number(n) => n.to_string(),
        Value::String(s) if s.is_empty() => "''".into(),
        Value::String(s) => s.clone(),
        Value::Sequence(items) => format!("[{}]", items.iter().map(inline).collect::<Vec<_>>().join(", ")),
        Value::Mapping(m) if m.is_empty() => "{}".into(),
        other => serde_yaml::to_string(other).unwrap_or_default().trim().replace('\n', " "),
    }
}

/// The rows of one struct's keys under `prefix`, nested structs expanded in place; every
/// key without a doc comment is named in `undocumented`.
fn rows(sources: &str, root: &str, prefix: &str, value: &Value, out: &mut Vec<String>, undocumented: &mut Vec<String>) {
    let fields = fields_of(sources, root).unwrap_or_else(|| panic!("no `pub struct {root}` in its section's sources"));
    let Value::Mapping(map) = value else { panic!("{prefix}: the default of {root} is not a mapping") };
    for (key, default) in map {
        let key = key.as_str().expect("string keys");
        let path = if prefix.is_empty() { key.to_string() } else { format!("{prefix}.{key}") };
        let field = fields.iter().find(|f| f.name == key);
        let nested = field.map(|f| f.ty.as_str()).filter(|ty| fields_of(sources, ty).is_some());
        match (default, nested) {
            (Value::Mapping(m), Some(ty)) if !m.is_empty() => rows(sources, ty, &path, default, out, undocumented),
            _ => {
                let doc = field.map(|f| f.doc.clone()).unwrap_or_default();
                if doc.is_empty() {
                    undocumented.push(path.clone());
                }
                out.push(format!(
                    "| `{path}` | `{}` | {} |",
                    inline(default).replace('|', "\\|"),
                    doc.replace('|', "\\|")
                ));
            }
        }
    }
}

fn reference(root: &Path) -> (String, Vec<String>) {
    let mut text = String::from(
        "# Config reference (generated)\n\n\
         Every config key with its default and meaning, generated from the config structs (their \
         `Default` and doc comments) by `tests/config_reference.rs`, which fails when this file \
         is out of date. A key is set in a manifest's section or on the command line \
         (`section.key=value`); [config.md](config.md) explains the early stages' keys at more \
         length.\n",
    );
    let mut undocumented = Vec::new();
    for section in sections() {
        let sources: String = section.sources.iter().map(|p| std::fs::read_to_string(root.join(p)).unwrap()).collect();
        let title = if section.key.is_empty() { "Top level".to_string() } else { format!("`{}:`", section.key) };
        text.push_str(&format!("\n## {title}\n\n| key | default | meaning |\n|---|---|---|\n"));
        let mut out = Vec::new();
        rows(&sources, section.root, section.key, &section.default, &mut out, &mut undocumented);
        text.push_str(&(out.join("\n") + "\n"));
    }
    (text, undocumented)
}

#[test]
fn the_config_reference_is_generated_from_the_config_structs() {
    let root = repo_root();
    let (expected, undocumented) = reference(&root);
    assert!(undocumented.is_empty(), "config keys without a doc comment on their field: {undocumented:?}");
    let path = root.join("docs/config-reference.md");
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    if committed != expected {
        let fresh = Path::new(env!("CARGO_TARGET_TMPDIR")).join("config-reference.md");
        std::fs::write(&fresh, &expected).unwrap();
        panic!("docs/config-reference.md is out of date: cp {} docs/config-reference.md", fresh.display());
    }
}
