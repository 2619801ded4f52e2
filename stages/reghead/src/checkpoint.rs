//! What a checkpoint says about itself, readable without libtorch (the report and the
//! no-`torch` build read it): the safetensors header is JSON, and `__meta__` a u8 tensor
//! holding this struct as JSON.

use crate::config::ModelConfig;
use crate::RegHeadError;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const FORMAT: &str = "rhpipe-reghead-1";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: String,
    pub model: ModelConfig,
    /// Optimiser steps taken.
    pub step: usize,
    /// Identities the network was trained on (a report must not score it on them unsaid).
    pub training_identities: Vec<String>,
    /// The training configuration (JSON), with its loss curve under `curve`.
    pub training: serde_json::Value,
    /// What identifies the training run: a resumed run must match it.
    pub fingerprint: String,
}

/// Reads `__meta__` from a checkpoint file (safetensors: an 8-byte little-endian header
/// length, the JSON header, then the tensors' bytes).
pub fn read_meta(path: &Path) -> Result<CheckpointMeta, RegHeadError> {
    let bad = |message: String| RegHeadError::Checkpoint { path: path.display().to_string(), message };
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    let length = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as usize)
        .ok_or_else(|| bad("shorter than a safetensors header".into()))?;
    let header: serde_json::Value = bytes
        .get(8..8 + length)
        .and_then(|h| serde_json::from_slice(h).ok())
        .ok_or_else(|| bad("not a safetensors file (unreadable header)".into()))?;
    let offsets = header
        .get("__meta__")
        .and_then(|m| m.get("data_offsets"))
        .and_then(|o| o.as_array())
        .ok_or_else(|| bad("no __meta__ entry: not an rhpipe RegHead checkpoint".into()))?;
    let range: Vec<usize> = offsets.iter().filter_map(|v| v.as_u64()).map(|v| v as usize + 8 + length).collect();
    let data = (range.len() == 2)
        .then(|| bytes.get(range[0]..range[1]))
        .flatten()
        .ok_or_else(|| bad("__meta__ lies outside the file".into()))?;
    let meta: CheckpointMeta = serde_json::from_slice(data).map_err(|e| bad(format!("__meta__: {e}")))?;
    if meta.format != FORMAT {
        return Err(bad(format!("format `{}`, this build reads `{FORMAT}`", meta.format)));
    }
    Ok(meta)
}
