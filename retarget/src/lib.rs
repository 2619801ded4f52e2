//! Retargeting human face tracking to the vocabulary's blendshapes (paper Sec. 3.5): a
//! tracker take in (`take`), per frame the vocabulary's weights out — by the semantic
//! `mapping` or by g_ψ (`mlp`, trained by `train` against the human face `rig`) — with the
//! head's pose (`pose`), optionally smoothed (`performance`).
//!
//! Everything but training is plain Rust: retargeting runs in the no-`torch` build.

pub mod arkit;
pub mod blend;
pub mod mapping;
pub mod mlp;
pub mod performance;
pub mod pose;
pub mod rig;
pub mod samples;
pub mod synthetic;
pub mod take;
#[cfg(feature = "torch")]
pub mod train;

pub use mapping::Mapping;
pub use mlp::Mlp;
pub use performance::{perform, Options, Performance, Weighting};
pub use take::{read_take, Take, TakeError};

/// g_ψ's two scores on coefficient vectors (lower is better for both).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Scores {
    /// Mean squared difference from the mapping's weights, per target.
    pub teacher_mse: f64,
    /// Mean geometric consistency loss on the human rig (cm²).
    pub consistency: f64,
}

/// Scores `weighting` on `vectors` against the mapping and the rig's Gram matrix.
pub fn score(weighting: &Weighting, mapping: &Mapping, gram: &rig::Gram, vectors: &[arkit::Coefficients]) -> Scores {
    let t = mapping.targets.len();
    let mut out = vec![0.0f32; t];
    let (mut mse, mut consistency) = (0.0f64, 0.0f64);
    for c in vectors {
        weighting.weights_into(c, &mut out);
        let teacher = mapping.weights(c);
        mse += out.iter().zip(&teacher).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>() / t as f64;
        consistency += gram.consistency(mapping, c, &out);
    }
    let n = vectors.len().max(1) as f64;
    Scores { teacher_mse: mse / n, consistency: consistency / n }
}
