//! LPIPS (Zhang et al. 2018), `lpips` 0.1.4 with `net='alex'`, `version='0.1'`, as
//! `../shared/PROTOCOL.md` defines it:
//!
//! 1. inputs in [0, 1] mapped to `2x - 1` (`legacy_01_input` skips this, only to reproduce
//!    tables that made that mistake);
//! 2. ScalingLayer: `(x - shift) / scale`, shift (-0.030, -0.088, -0.188), scale (0.458,
//!    0.448, 0.450);
//! 3. torchvision AlexNet `features`, taps after relu1..relu5 (slices [0:2], [2:5], [5:8],
//!    [8:10], [10:12]: 64/192/384/256/256 channels);
//! 4. each tap divided by `sqrt(sum_c x^2) + 1e-10`, squared difference, the 1x1 conv
//!    `lin{k}` (no bias), spatial mean; the sum over the five taps.
//!
//! Weights: one safetensors file with `conv{1..5}.weight`, `conv{1..5}.bias` (the AlexNet
//! trunk) and `lin{0..4}.weight` (the linear heads), written by
//! `scripts/export_lpips_weights.py` from torchvision's ImageNet AlexNet and the `lpips`
//! wheel's `alex.pth` (standard LPIPS), or from `lpips.LPIPS(pnet_rand=True)` with a seed
//! (the parity fixture of the golden test: not standard LPIPS).

// On tch tensors `a = a + b` makes a new tensor while `a += b` is an in-place `add_`, which
// autograd refuses on a tensor saved for the backward pass: the loss sums keep the first form.
#![allow(clippy::assign_op_pattern)]

//!
//! Everything that links libtorch is behind the `torch` feature (on by default). Without it
//! the crate keeps its API so the rest of rhpipe builds unchanged: [`AVAILABLE`] is false,
//! [`Lpips::load`] returns [`LpipsError::Unavailable`], and no CUDA device is seen.

#[cfg(feature = "torch")]
mod model;
#[cfg(feature = "torch")]
pub use model::{cuda_device, Device, Features, Lpips};

#[cfg(not(feature = "torch"))]
mod unavailable;
#[cfg(not(feature = "torch"))]
pub use unavailable::{cuda_device, Device, Features, Lpips};

/// Whether this build computes LPIPS (it was built with the `torch` feature).
pub const AVAILABLE: bool = cfg!(feature = "torch");

#[derive(Debug, thiserror::Error)]
pub enum LpipsError {
    #[error("{path}: cannot read LPIPS weights: {message}")]
    Read { path: String, message: String },
    #[error("{path}: LPIPS weights lack `{name}` (expected conv1..5.weight/bias and lin0..4.weight)")]
    Missing { path: String, name: String },
    #[error("{path}: `{name}` has shape {found:?}, expected {expected:?}")]
    Shape { path: String, name: String, found: Vec<i64>, expected: Vec<i64> },
    #[cfg(feature = "torch")]
    #[error("LPIPS forward pass failed: {0}")]
    Torch(#[from] tch::TchError),
    #[error("LPIPS compares two (B, 3, H, W) batches of one shape; got {found:?} and {expected:?}")]
    Input { found: Vec<i64>, expected: Vec<i64> },
    #[error("{path}: this rhpipe was built without the `torch` feature, so it has no LPIPS (build with default features and libtorch: scripts/setup.sh)")]
    Unavailable { path: String },
}
