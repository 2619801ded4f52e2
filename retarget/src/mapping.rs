//! The semantic mapping from ARKit coefficients to the vocabulary's weights: a YAML file the
//! user can edit (`assets/mapping.yaml` is the default and documents the format), checked
//! against the vocabulary when it is loaded and then a per-frame function with no
//! optimisation (the teacher g_ψ is trained from, and the `model=none` path).

use crate::arkit::{self, Coefficients};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The default mapping (for the RegHead release's vocabulary).
pub const DEFAULT_MAPPING: &str = include_str!("../assets/mapping.yaml");

#[derive(Debug, thiserror::Error)]
#[error("mapping {source_name}: {message}")]
pub struct MappingError {
    pub source_name: String,
    pub message: String,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Combine {
    #[default]
    Sum,
    Max,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignalSpec {
    /// ARKit name → weight.
    pub inputs: BTreeMap<String, f32>,
    #[serde(default)]
    pub combine: Combine,
    #[serde(default = "one")]
    pub multiplier: f32,
    #[serde(default)]
    pub offset: f32,
    #[serde(default = "unit_range")]
    pub clamp: [f32; 2],
}

fn one() -> f32 {
    1.0
}

fn unit_range() -> [f32; 2] {
    [0.0, 1.0]
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupSpec {
    pub name: String,
    pub signal: String,
    /// The target the group's targets contain (their weight is subtracted from it).
    #[serde(default)]
    pub base: Option<String>,
    /// `[signal value, target or null (the neutral)]`, values increasing.
    pub keys: Vec<(f32, Option<String>)>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MappingSpec {
    pub signals: BTreeMap<String, SignalSpec>,
    pub groups: Vec<GroupSpec>,
    /// Vocabulary expression → its ARKit coefficients on a human face.
    pub exemplars: BTreeMap<String, BTreeMap<String, f32>>,
}

struct Signal {
    inputs: Vec<(usize, f32)>,
    combine: Combine,
    multiplier: f32,
    offset: f32,
    clamp: [f32; 2],
}

impl Signal {
    fn value(&self, c: &Coefficients) -> f32 {
        let terms = self.inputs.iter().map(|&(i, w)| w * c[i]);
        let combined = match self.combine {
            Combine::Sum => terms.sum::<f32>(),
            Combine::Max => terms.fold(f32::NEG_INFINITY, f32::max),
        };
        (combined * self.multiplier + self.offset).clamp(self.clamp[0], self.clamp[1])
    }
}

struct Group {
    signal: usize,
    base: Option<usize>,
    /// (value, target index into [`Mapping::targets`] or None for the neutral).
    keys: Vec<(f32, Option<usize>)>,
}

/// A loaded mapping: `weights` of a frame, the exemplars of every vocabulary expression.
pub struct Mapping {
    /// The vocabulary's expressions but the neutral, in vocabulary order: the weights' order.
    pub targets: Vec<String>,
    signals: Vec<Signal>,
    groups: Vec<Group>,
    /// The neutral's exemplar, and each target's (ARKit coefficients).
    pub neutral_exemplar: Coefficients,
    pub target_exemplars: Vec<Coefficients>,
}

impl Mapping {
    /// The default mapping for `vocabulary` (its expressions, the neutral among them).
    pub fn default_for(expressions: &[String], neutral: &str) -> Result<Mapping, MappingError> {
        Mapping::parse(DEFAULT_MAPPING, "(built-in default)", expressions, neutral)
    }

    pub fn from_file(path: &Path, expressions: &[String], neutral: &str) -> Result<Mapping, MappingError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| MappingError { source_name: path.display().to_string(), message: e.to_string() })?;
        Mapping::parse(&text, &path.display().to_string(), expressions, neutral)
    }

    pub fn parse(
        text: &str,
        source_name: &str,
        expressions: &[String],
        neutral: &str,
    ) -> Result<Mapping, MappingError> {
        let error = |message: String| MappingError { source_name: source_name.to_string(), message };
        let spec: MappingSpec = serde_yaml::from_str(text).map_err(|e| error(e.to_string()))?;
        let targets: Vec<String> = expressions.iter().filter(|e| *e != neutral).cloned().collect();
        let coefficient = |name: &str, at: &str| {
            arkit::index(name)
                .filter(|_| name.starts_with(|c: char| c.is_ascii_lowercase()))
                .ok_or_else(|| error(format!("{at}: `{name}` is not an ARKit coefficient (e.g. jawOpen)")))
        };
        let target = |name: &str, at: &str| {
            targets.iter().position(|t| t == name).ok_or_else(|| {
                let why = if name == neutral { " (the neutral is `null`)" } else { "" };
                error(format!("{at}: `{name}` is not a target of the vocabulary{why} ({})", targets.join(", ")))
            })
        };
        let signal_names: Vec<&String> = spec.signals.keys().collect();
        let mut signals = Vec::new();
        for (name, s) in &spec.signals {
            let at = format!("signals.{name}");
            let inputs = s
                .inputs
                .iter()
                .map(|(c, w)| Ok((coefficient(c, &at)?, *w)))
                .collect::<Result<Vec<_>, MappingError>>()?;
            if inputs.is_empty() || !s.clamp.iter().all(|c| c.is_finite()) || s.clamp[0] > s.clamp[1] {
                return Err(error(format!("{at}: needs inputs and a clamp [low, high] with low <= high")));
            }
            signals.push(Signal {
                inputs,
                combine: s.combine,
                multiplier: s.multiplier,
                offset: s.offset,
                clamp: s.clamp,
            });
        }
        let mut groups = Vec::new();
        for g in &spec.groups {
            let at = format!("groups.{}", g.name);
            let signal = signal_names
                .iter()
                .position(|s| **s == g.signal)
                .ok_or_else(|| error(format!("{at}: no signal `{}`", g.signal)))?;
            let base = g.base.as_deref().map(|b| target(b, &format!("{at}.base"))).transpose()?;
            let keys = g
                .keys
                .iter()
                .map(|(v, t)| Ok((*v, t.as_deref().map(|t| target(t, &format!("{at}.keys"))).transpose()?)))
                .collect::<Result<Vec<_>, MappingError>>()?;
            if keys.is_empty() || keys.iter().any(|k| !k.0.is_finite()) || keys.windows(2).any(|w| w[1].0 <= w[0].0) {
                return Err(error(format!("{at}.keys: one or more [value, target] with strictly increasing values")));
            }
            groups.push(Group { signal, base, keys });
        }
        let exemplar = |name: &str| -> Result<Coefficients, MappingError> {
            let values =
                spec.exemplars.get(name).ok_or_else(|| error(format!("exemplars: no exemplar for `{name}`")))?;
            let mut c = [0.0f32; 52];
            for (k, v) in values {
                c[coefficient(k, &format!("exemplars.{name}"))?] = *v;
            }
            Ok(c)
        };
        if let Some(unknown) = spec.exemplars.keys().find(|k| !expressions.contains(k)) {
            return Err(error(format!("exemplars: `{unknown}` is not a vocabulary expression")));
        }
        let neutral_exemplar = exemplar(neutral)?;
        let target_exemplars = targets.iter().map(|t| exemplar(t)).collect::<Result<_, _>>()?;
        Ok(Mapping { targets, signals, groups, neutral_exemplar, target_exemplars })
    }

    /// The vocabulary weights of one frame into `out` (one per [`Mapping::targets`]).
    pub fn weights_into(&self, c: &Coefficients, out: &mut [f32]) {
        out.fill(0.0);
        for group in &self.groups {
            let s = self.signals[group.signal].value(c);
            let keys = &group.keys;
            let upper = keys.iter().position(|k| k.0 > s).unwrap_or(keys.len());
            let shares: [(Option<usize>, f32); 2] = if upper == 0 {
                [(keys[0].1, 1.0), (None, 0.0)]
            } else if upper == keys.len() {
                [(keys[upper - 1].1, 1.0), (None, 0.0)]
            } else {
                let (lo, hi) = (keys[upper - 1], keys[upper]);
                let a = (s - lo.0) / (hi.0 - lo.0);
                [(lo.1, 1.0 - a), (hi.1, a)]
            };
            for (target, weight) in shares {
                if let Some(t) = target {
                    out[t] += weight;
                    if let Some(b) = group.base {
                        out[b] -= weight;
                    }
                }
            }
        }
    }

    pub fn weights(&self, c: &Coefficients) -> Vec<f32> {
        let mut out = vec![0.0; self.targets.len()];
        self.weights_into(c, &mut out);
        out
    }
}

/// Where a mapping comes from: the built-in default or a file.
pub fn load(file: Option<&PathBuf>, expressions: &[String], neutral: &str) -> Result<Mapping, MappingError> {
    match file {
        Some(path) => Mapping::from_file(path, expressions, neutral),
        None => Mapping::default_for(expressions, neutral),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The RegHead release's expressions and neutral (`rhpipe_stages::release::vocabulary`).
    fn vocabulary() -> (Vec<String>, String) {
        let v = rhpipe_stages::release::vocabulary();
        (v.expressions, v.neutral)
    }

    fn weights_of(pairs: &[(&str, f32)]) -> BTreeMap<String, f32> {
        let (e, n) = vocabulary();
        let mapping = Mapping::default_for(&e, &n).unwrap();
        let mut c = [0.0f32; 52];
        for (name, v) in pairs {
            c[arkit::index(name).unwrap()] = *v;
        }
        mapping.targets.iter().cloned().zip(mapping.weights(&c)).collect()
    }

    #[test]
    fn a_face_at_rest_is_the_closed_mouth_and_a_wide_jaw_the_neutral() {
        let rest = weights_of(&[]);
        assert_eq!(rest["close_m_o_e"], 1.0);
        assert!(rest.iter().filter(|(k, _)| *k != "close_m_o_e").all(|(_, w)| *w == 0.0));
        assert!(weights_of(&[("jawOpen", 0.6)]).values().all(|w| w.abs() < 1e-4));
        let half = weights_of(&[("jawOpen", 0.3)]);
        assert!((half["halfo_m_o_e"] - 1.0).abs() < 1e-3, "{half:?}");
    }

    #[test]
    fn blinks_are_in_betweens_over_the_closed_mouth() {
        let w = weights_of(&[("eyeBlinkLeft", 0.625), ("eyeBlinkRight", 0.625)]);
        assert!((w["close_m_halfo_e"] - 0.5).abs() < 1e-5 && (w["close_m_0_25o_e"] - 0.5).abs() < 1e-5, "{w:?}");
        // The eye targets contain the closed mouth: the base pays for them.
        assert!(w["close_m_o_e"].abs() < 1e-5, "{w:?}");
        let closed = weights_of(&[("eyeBlinkLeft", 1.0), ("eyeBlinkRight", 1.0), ("jawOpen", 0.6)]);
        assert_eq!(closed["close_m_close_e"], 1.0);
        assert_eq!(closed["close_m_o_e"], -1.0);
    }

    #[test]
    fn bad_files_name_what_is_wrong() {
        let (e, n) = vocabulary();
        let bad = DEFAULT_MAPPING.replace("halfo_m_o_e]", "half_open]");
        let err = Mapping::parse(&bad, "m.yaml", &e, &n).err().unwrap().to_string();
        assert!(err.contains("m.yaml") && err.contains("groups.mouth.keys") && err.contains("half_open"), "{err}");
        let bad = DEFAULT_MAPPING.replace("{jawOpen: 1.0}", "{JawOpenn: 1.0}");
        let err = Mapping::parse(&bad, "m.yaml", &e, &n).err().unwrap().to_string();
        assert!(err.contains("signals.mouth_open") && err.contains("JawOpenn"), "{err}");
    }
}
