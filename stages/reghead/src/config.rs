//! The network's architecture and its ablation switches (paper Table 2), recorded in every
//! checkpoint so that inference rebuilds exactly the network that was trained.

use serde::{Deserialize, Serialize};

/// How each coarsely warped anchor gathers its local voxel tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Neighbourhood {
    /// The paper's structured stencil: 8 offsets on the shell r = 1 (the cube's corners)
    /// and 26 each on r = 2 and r = 3 (the 26 directions scaled), invalid slots snapped to
    /// the nearest valid voxel within `snap_radius` (appendix, "Structured stencil").
    Stencil,
    /// The ablation: the same number of nearest valid voxels (k-NN in voxel space).
    Knn,
}

/// `model:` — the network's shape. Small by default: it trains on 2 CPU cores and infers
/// a 3000-anchor identity in about a second (BENCHMARKS.md); the paper's GPUs afford more.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Token width d.
    pub width: usize,
    /// Attention heads (each of width `width / heads`).
    pub heads: usize,
    /// Octaves of the positions' Fourier encoding (`sin/cos(2^l pi x)`, l < this).
    pub frequencies: usize,
    /// Global tokens: target voxels drawn per target (fewer when it has fewer valid voxels).
    pub global_tokens: usize,
    /// Neighbours of each anchor in the anchor-graph self-attention.
    pub graph_neighbours: usize,
    /// The local matcher's neighbourhood: `stencil` (the paper's structured slots) or `knn`
    /// (the ablation).
    pub neighbourhood: Neighbourhood,
    /// Invalid stencil slots snap to the nearest valid voxel within this many voxels
    /// (Chebyshev); 0 leaves them masked.
    pub snap_radius: usize,
    /// Ablation switches: the global matcher (else the coarse transform is the identity),
    /// the local matcher (else the residual is the identity), the segmentation channels in
    /// every token (else zeroed). `train` refuses both matchers off: the network would
    /// predict the identity for every target, with nothing to learn.
    pub global_matcher: bool,
    pub local_matcher: bool,
    pub segmentation: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            width: 32,
            heads: 2,
            frequencies: 6,
            global_tokens: 1024,
            graph_neighbours: 8,
            neighbourhood: Neighbourhood::Stencil,
            snap_radius: 1,
            global_matcher: true,
            local_matcher: true,
            segmentation: true,
        }
    }
}

/// Voxel feature channels every token carries: the 8 of `voxelize.features=geometry`
/// (density, normal, albedo, offset) and the 2 segmentation channels (eye, mouth).
pub const TOKEN_CHANNELS: usize = 10;
/// The albedo's place among the token channels (the splat renderer's RGB).
pub const ALBEDO: std::ops::Range<usize> = 4..7;
/// The segmentation's place among the token channels.
pub const SEGMENTATION: std::ops::Range<usize> = 8..10;
