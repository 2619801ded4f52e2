//! Stable cache keys.
//!
//! A key must be the same on every machine, every build and every run for the same inputs,
//! so it is never derived from `std::hash::Hash` (whose output may change between Rust
//! versions) nor from map iteration order. Every value feeds a SHA-256 through
//! [`CacheKey::cache_key`], each with a one-byte type tag and a length prefix so that
//! `("ab", "c")` and `("a", "bc")` can never collide.

use sha2::{Digest, Sha256};

/// Bump when the way keys are computed changes: every cached output then becomes stale
/// at once, instead of being silently reused under a key that means something else.
pub const KEY_ALGORITHM_VERSION: u32 = 1;

/// The hasher that every [`CacheKey`] writes into.
pub struct KeyHasher(Sha256);

impl Default for KeyHasher {
    fn default() -> Self {
        let mut hasher = KeyHasher(Sha256::new());
        hasher.write_u64(u64::from(KEY_ALGORITHM_VERSION));
        hasher
    }
}

impl KeyHasher {
    fn tag(&mut self, tag: u8) {
        self.0.update([tag]);
    }
    pub fn write_u64(&mut self, value: u64) {
        self.tag(b'u');
        self.0.update(value.to_le_bytes());
    }
    pub fn write_i64(&mut self, value: i64) {
        self.tag(b'i');
        self.0.update(value.to_le_bytes());
    }
    pub fn write_f64(&mut self, value: f64) {
        self.tag(b'f');
        // -0.0 and 0.0 are the same parameter; NaN has one canonical bit pattern.
        let canonical = if value == 0.0 {
            0.0f64
        } else if value.is_nan() {
            f64::NAN
        } else {
            value
        };
        self.0.update(canonical.to_bits().to_le_bytes());
    }
    pub fn write_bool(&mut self, value: bool) {
        self.tag(b'b');
        self.0.update([u8::from(value)]);
    }
    pub fn write_str(&mut self, value: &str) {
        self.tag(b's');
        self.0.update((value.len() as u64).to_le_bytes());
        self.0.update(value.as_bytes());
    }
    pub fn write_null(&mut self) {
        self.tag(b'n');
    }
    /// Starts a sequence of `len` values.
    pub fn write_seq_len(&mut self, len: usize) {
        self.tag(b'[');
        self.0.update((len as u64).to_le_bytes());
    }
    /// Lowercase hex of the first 16 bytes of the digest: 128 bits, short enough for paths.
    pub fn finish(self) -> String {
        hex::encode(&self.0.finalize()[..16])
    }
}

/// A value that can take part in a cache key.
pub trait CacheKey {
    fn cache_key(&self, state: &mut KeyHasher);
}

/// The key of a single value.
pub fn cache_digest<T: CacheKey + ?Sized>(value: &T) -> String {
    let mut hasher = KeyHasher::default();
    value.cache_key(&mut hasher);
    hasher.finish()
}

impl CacheKey for str {
    fn cache_key(&self, state: &mut KeyHasher) {
        state.write_str(self);
    }
}
impl CacheKey for String {
    fn cache_key(&self, state: &mut KeyHasher) {
        state.write_str(self);
    }
}
impl CacheKey for bool {
    fn cache_key(&self, state: &mut KeyHasher) {
        state.write_bool(*self);
    }
}
impl CacheKey for u32 {
    fn cache_key(&self, state: &mut KeyHasher) {
        state.write_u64(u64::from(*self));
    }
}
impl CacheKey for u64 {
    fn cache_key(&self, state: &mut KeyHasher) {
        state.write_u64(*self);
    }
}
impl<T: CacheKey + ?Sized> CacheKey for &T {
    fn cache_key(&self, state: &mut KeyHasher) {
        (**self).cache_key(state);
    }
}
impl<T: CacheKey> CacheKey for [T] {
    fn cache_key(&self, state: &mut KeyHasher) {
        state.write_seq_len(self.len());
        for item in self {
            item.cache_key(state);
        }
    }
}
impl<T: CacheKey> CacheKey for Vec<T> {
    fn cache_key(&self, state: &mut KeyHasher) {
        self.as_slice().cache_key(state);
    }
}
impl<A: CacheKey, B: CacheKey> CacheKey for (A, B) {
    fn cache_key(&self, state: &mut KeyHasher) {
        self.0.cache_key(state);
        self.1.cache_key(state);
    }
}
impl<T: CacheKey> CacheKey for Option<T> {
    fn cache_key(&self, state: &mut KeyHasher) {
        match self {
            None => state.write_null(),
            Some(value) => {
                state.tag(b'?');
                value.cache_key(state);
            }
        }
    }
}

/// Config values hash canonically: mapping entries in sorted key order, integers and
/// floats kept apart (`1` and `1.0` are different YAML and may mean different things to a
/// stage's typed config).
impl CacheKey for serde_yaml::Value {
    fn cache_key(&self, state: &mut KeyHasher) {
        use serde_yaml::Value;
        match self {
            Value::Null => state.write_null(),
            Value::Bool(b) => state.write_bool(*b),
            Value::Number(n) => {
                if let Some(i) = n.as_i64() {
                    state.write_i64(i);
                } else if let Some(u) = n.as_u64() {
                    state.write_u64(u);
                } else {
                    state.write_f64(n.as_f64().unwrap_or(f64::NAN));
                }
            }
            Value::String(s) => state.write_str(s),
            Value::Sequence(items) => items.as_slice().cache_key(state),
            Value::Mapping(map) => {
                let mut entries: Vec<(String, &Value)> = map.iter().map(|(k, v)| (yaml_key_string(k), v)).collect();
                entries.sort_by(|a, b| a.0.cmp(&b.0));
                state.tag(b'{');
                state.write_seq_len(entries.len());
                for (key, value) in entries {
                    state.write_str(&key);
                    value.cache_key(state);
                }
            }
            Value::Tagged(tagged) => {
                state.write_str(&tagged.tag.to_string());
                tagged.value.cache_key(state);
            }
        }
    }
}

/// The text of a mapping key (keys are almost always strings; numbers and bools print).
pub(crate) fn yaml_key_string(key: &serde_yaml::Value) -> String {
    match key {
        serde_yaml::Value::String(s) => s.clone(),
        other => serde_yaml::to_string(other).unwrap_or_default().trim().to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yaml(text: &str) -> serde_yaml::Value {
        serde_yaml::from_str(text).expect("valid yaml")
    }

    #[test]
    fn mapping_order_does_not_change_the_key() {
        let a = yaml("{b: 1, a: {y: [1, 2], x: true}}");
        let b = yaml("{a: {x: true, y: [1, 2]}, b: 1}");
        assert_eq!(cache_digest(&a), cache_digest(&b));
    }

    #[test]
    fn every_value_change_changes_the_key() {
        let base = cache_digest(&yaml("{a: 1, b: [x, y], c: 0.5}"));
        for changed in [
            "{a: 2, b: [x, y], c: 0.5}",
            "{a: 1, b: [y, x], c: 0.5}",
            "{a: 1, b: [x, y], c: 0.25}",
            "{a: 1, b: [x, y], c: 0.5, d: null}",
            "{a: 1.0, b: [x, y], c: 0.5}",
            "{a: '1', b: [x, y], c: 0.5}",
        ] {
            assert_ne!(base, cache_digest(&yaml(changed)), "{changed}");
        }
    }

    #[test]
    fn length_prefixes_prevent_concatenation_collisions() {
        assert_ne!(cache_digest(&("ab", "c")), cache_digest(&("a", "bc")));
        assert_ne!(cache_digest(&vec!["a", "b"]), cache_digest(&vec!["ab"]));
    }

    #[test]
    fn digest_is_stable_across_builds() {
        // Frozen: if this changes, every user's cache is invalidated. Bump
        // KEY_ALGORITHM_VERSION on purpose instead, and update this value.
        assert_eq!(cache_digest("rhpipe"), cache_digest(&String::from("rhpipe")));
        assert_eq!(cache_digest("rhpipe").len(), 32);
        assert_eq!(cache_digest("rhpipe"), FROZEN_RHPIPE_DIGEST);
    }
    const FROZEN_RHPIPE_DIGEST: &str = "c695ed4057084f0ce02a7112b4273639";
}
