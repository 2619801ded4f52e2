//! The resolved config tree: built-in defaults, then the manifest, then command-line
//! overrides, each layer allowed to set only keys that already exist (a typo is an error
//! with a suggestion, never a silently ignored key), except `+key=value` which adds.

use crate::cache_key::yaml_key_string;
use crate::error::{did_you_mean, ConfigError};
use crate::overrides::{Override, OverrideOp};
use serde::de::DeserializeOwned;
use serde_yaml::{Mapping, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

#[derive(Debug, Clone)]
pub struct ConfigTree {
    root: Value,
    /// Dotted key -> the manifest file (or `command line`) that last set it, so an invalid
    /// value's error can say where to fix it.
    origins: BTreeMap<String, String>,
}

impl PartialEq for ConfigTree {
    fn eq(&self, other: &Self) -> bool {
        self.root == other.root
    }
}

impl ConfigTree {
    /// `defaults` must be a mapping.
    pub fn new(defaults: Value) -> Self {
        let root = if defaults.is_mapping() { defaults } else { Value::Mapping(Mapping::new()) };
        ConfigTree { root, origins: BTreeMap::new() }
    }

    /// A resolved config written by an earlier run, used as it is (no defaults layered in).
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let manifest_error = |message: String| ConfigError::Manifest { path: path.to_path_buf(), message };
        let text = std::fs::read_to_string(path).map_err(|e| manifest_error(e.to_string()))?;
        let value: Value = serde_yaml::from_str(&text).map_err(|e| manifest_error(e.to_string()))?;
        if !value.is_mapping() {
            return Err(manifest_error("the top level must be a mapping of config keys".to_string()));
        }
        let origins = collect_leaves(&value).into_iter().map(|key| (key, path.display().to_string())).collect();
        Ok(ConfigTree { root: value, origins })
    }

    pub fn as_value(&self) -> &Value {
        &self.root
    }

    pub fn to_yaml(&self) -> String {
        serde_yaml::to_string(&self.root).unwrap_or_default()
    }

    /// Merges a manifest file over the tree.
    pub fn merge_manifest_file(&mut self, path: &Path) -> Result<(), ConfigError> {
        let manifest_error = |message: String| ConfigError::Manifest { path: path.to_path_buf(), message };
        let text = std::fs::read_to_string(path).map_err(|e| manifest_error(e.to_string()))?;
        let value: Value = serde_yaml::from_str(&text).map_err(|e| manifest_error(e.to_string()))?;
        match value {
            Value::Null => Ok(()),
            Value::Mapping(_) => self.merge(&value, &path.display().to_string()),
            _ => Err(manifest_error("the top level must be a mapping of config keys".to_string())),
        }
    }

    /// Merges `layer` over the tree: mappings merge key by key, anything else replaces.
    pub fn merge(&mut self, layer: &Value, origin: &str) -> Result<(), ConfigError> {
        let known = self.dotted_keys();
        merge_into(&mut self.root, layer, &mut Vec::new(), origin, &known)?;
        for key in collect_leaves(layer) {
            self.origins.insert(key, origin.to_string());
        }
        Ok(())
    }

    pub fn apply(&mut self, ov: &Override) -> Result<(), ConfigError> {
        let origin = "command line";
        let key = ov.dotted();
        let exists = self.get(&ov.path).is_some();
        let unknown = || ConfigError::UnknownKey {
            key: key.clone(),
            origin: origin.to_string(),
            suggestion: did_you_mean(&key, self.dotted_keys().iter().map(String::as_str)),
        };
        match ov.op {
            OverrideOp::Set if !exists => Err(unknown()),
            OverrideOp::Add if exists => Err(ConfigError::KeyExists { key, origin: origin.to_string() }),
            OverrideOp::Delete => {
                let Some(current) = self.get(&ov.path) else { return Err(unknown()) };
                if let Some(expected) = &ov.value {
                    if current != expected {
                        return Err(ConfigError::DeleteMismatch {
                            key,
                            expected: inline_yaml(expected),
                            actual: inline_yaml(current),
                        });
                    }
                }
                let (last, parents) = ov.path.split_last().expect("a parsed override has a key");
                if let Some(Value::Mapping(map)) = self.get_mut(parents) {
                    map.remove(last.as_str());
                }
                Ok(())
            }
            _ => {
                let value = ov.value.clone().unwrap_or(Value::Null);
                self.set(&ov.path, value, origin)?;
                self.origins.insert(key, origin.to_string());
                Ok(())
            }
        }
    }

    pub fn get(&self, path: &[String]) -> Option<&Value> {
        path.iter().try_fold(&self.root, |node, part| node.as_mapping()?.get(part.as_str()))
    }

    fn get_mut(&mut self, path: &[String]) -> Option<&mut Value> {
        path.iter().try_fold(&mut self.root, |node, part| node.as_mapping_mut()?.get_mut(part.as_str()))
    }

    fn set(&mut self, path: &[String], value: Value, origin: &str) -> Result<(), ConfigError> {
        let mut node = &mut self.root;
        for (depth, part) in path.iter().enumerate() {
            if node.is_null() {
                *node = Value::Mapping(Mapping::new());
            }
            let Some(map) = node.as_mapping_mut() else {
                return Err(ConfigError::Invalid {
                    section: path[..depth].join("."),
                    message: format!("is not a mapping, so it has no key `{part}` ({origin})"),
                });
            };
            if depth + 1 == path.len() {
                map.insert(Value::String(part.clone()), value);
                return Ok(());
            }
            node = map.entry(Value::String(part.clone())).or_insert(Value::Null);
        }
        Ok(())
    }

    /// Every key path in the tree, dotted (interior keys too).
    pub fn dotted_keys(&self) -> Vec<String> {
        let mut out = Vec::new();
        collect_keys(&self.root, "", &mut out);
        out
    }

    /// Deserializes one top-level section into its typed config. The typed config rejects
    /// unknown keys and wrong types; the error names the section.
    pub fn section<T: DeserializeOwned>(&self, name: &str) -> Result<T, ConfigError> {
        let value = self.get(&[name.to_string()]).cloned().unwrap_or(Value::Null);
        serde_yaml::from_value(value).map_err(|e| ConfigError::Invalid {
            section: name.to_string(),
            message: format!("{e}{}", self.where_set(name)),
        })
    }

    /// ` (set in m.yaml, command line)`: where the keys of a section were given, if not the defaults.
    fn where_set(&self, section: &str) -> String {
        let prefix = format!("{section}.");
        let origins: BTreeSet<&str> = self
            .origins
            .iter()
            .filter(|(k, _)| *k == section || k.starts_with(&prefix))
            .map(|(_, o)| o.as_str())
            .collect();
        if origins.is_empty() {
            String::new()
        } else {
            format!(" (set in {})", origins.into_iter().collect::<Vec<_>>().join(", "))
        }
    }
}

fn inline_yaml(value: &Value) -> String {
    serde_yaml::to_string(value).unwrap_or_default().trim().to_string()
}

/// The dotted keys of a layer's leaves (values that are not mappings).
fn collect_leaves(layer: &Value) -> Vec<String> {
    fn walk(node: &Value, prefix: &str, out: &mut Vec<String>) {
        match node {
            Value::Mapping(map) => {
                for (key, value) in map {
                    let dotted = if prefix.is_empty() {
                        yaml_key_string(key)
                    } else {
                        format!("{prefix}.{}", yaml_key_string(key))
                    };
                    walk(value, &dotted, out);
                }
            }
            _ if !prefix.is_empty() => out.push(prefix.to_string()),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(layer, "", &mut out);
    out
}

fn collect_keys(node: &Value, prefix: &str, out: &mut Vec<String>) {
    if let Value::Mapping(map) = node {
        for (key, value) in map {
            let dotted =
                if prefix.is_empty() { yaml_key_string(key) } else { format!("{prefix}.{}", yaml_key_string(key)) };
            collect_keys(value, &dotted, out);
            out.push(dotted);
        }
    }
}

fn merge_into(
    base: &mut Value,
    layer: &Value,
    path: &mut Vec<String>,
    origin: &str,
    known: &[String],
) -> Result<(), ConfigError> {
    match (base, layer) {
        (Value::Mapping(base_map), Value::Mapping(layer_map)) => {
            for (key, value) in layer_map {
                let name = yaml_key_string(key);
                path.push(name.clone());
                match base_map.get_mut(name.as_str()) {
                    Some(existing) => merge_into(existing, value, path, origin, known)?,
                    None => {
                        let dotted = path.join(".");
                        return Err(ConfigError::UnknownKey {
                            suggestion: did_you_mean(&dotted, known.iter().map(String::as_str)),
                            key: dotted,
                            origin: origin.to_string(),
                        });
                    }
                }
                path.pop();
            }
            Ok(())
        }
        (base, layer) => {
            *base = layer.clone();
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::overrides::parse_override;

    fn tree() -> ConfigTree {
        ConfigTree::new(
            serde_yaml::from_str("{cache: .rhpipe/cache, ingest: {root: x, decode: true, exts: [jpg]}}").unwrap(),
        )
    }

    #[test]
    fn overrides_set_add_delete() {
        let mut t = tree();
        t.apply(&parse_override("ingest.decode=false").unwrap()).unwrap();
        t.apply(&parse_override("+ingest.extra=1").unwrap()).unwrap();
        t.apply(&parse_override("~ingest.exts").unwrap()).unwrap();
        let expected: Value =
            serde_yaml::from_str("{cache: .rhpipe/cache, ingest: {root: x, decode: false, extra: 1}}").unwrap();
        assert_eq!(t.as_value(), &expected);
    }

    #[test]
    fn unknown_key_suggests_the_nearest() {
        let mut t = tree();
        let err = t.apply(&parse_override("ingest.decod=false").unwrap()).unwrap_err();
        match err {
            ConfigError::UnknownKey { key, suggestion, .. } => {
                assert_eq!(key, "ingest.decod");
                assert_eq!(suggestion.as_deref(), Some("ingest.decode"));
            }
            other => panic!("{other}"),
        }
        assert!(matches!(t.apply(&parse_override("+ingest.root=y").unwrap()), Err(ConfigError::KeyExists { .. })));
        assert!(matches!(t.apply(&parse_override("~ingest.root=z").unwrap()), Err(ConfigError::DeleteMismatch { .. })));
        assert!(matches!(t.apply(&parse_override("~nothing").unwrap()), Err(ConfigError::UnknownKey { .. })));
    }

    #[test]
    fn an_invalid_value_names_the_file_that_set_it() {
        let mut t = ConfigTree::new(serde_yaml::from_str("{shards: 1, ingest: {decode: true}}").unwrap());
        t.merge(&serde_yaml::from_str("{shards: many}").unwrap(), "manifests/m.yaml").unwrap();
        let err = t.section::<u32>("shards").unwrap_err().to_string();
        assert!(err.contains("set in manifests/m.yaml"), "{err}");
        t.apply(&parse_override("ingest.decode=maybe").unwrap()).unwrap();
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct Ingest {
            decode: bool,
        }
        let err = t.section::<Ingest>("ingest").unwrap_err().to_string();
        assert!(err.contains("set in command line"), "{err}");
    }

    #[test]
    fn manifest_layers_reject_unknown_keys() {
        let mut t = tree();
        let layer: Value = serde_yaml::from_str("{ingest: {rooot: y}}").unwrap();
        let err = t.merge(&layer, "m.yaml").unwrap_err().to_string();
        assert!(err.contains("ingest.rooot") && err.contains("ingest.root") && err.contains("m.yaml"), "{err}");
    }
}
