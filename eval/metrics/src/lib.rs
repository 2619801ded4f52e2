//! The metrics of `../shared/PROTOCOL.md`, on rendered views (row-major, top-left first).
//! Every function here has a golden test against its reference implementation
//! (`tests/golden/make_golden.py`: scikit-image, a numpy port of the 3DGS SSIM, scipy's
//! cKDTree, numpy). Sums are in f64 in a fixed order, so results do not depend on threads.
//!
//! | metric | definition | reference |
//! |---|---|---|
//! | [`psnr`] | `10 log10(1 / MSE)` over all pixels and 3 channels, data range 1; `inf` when equal | 3DGS `psnr`, skimage `peak_signal_noise_ratio(data_range=1)` |
//! | [`psnr_capped`] | [`psnr`], at most [`PSNR_CEILING_DB`] (what evaluation records, so a mean is finite) | piq `psnr` (MSE + 1e-8) on identical images |
//! | [`ssim`] `Gs3d` | 11-tap Gaussian (sigma 1.5), zero padding 5 ("same" map), C1 = 0.01², C2 = 0.03², population covariance, mean over H W C | 3DGS `loss_utils.ssim` |
//! | [`ssim`] `Skimage` | the same window, the 5-pixel border cropped (valid region) | skimage `structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=-1)` |
//! | [`chamfer`], [`visible_chamfer`] | mean over P of the Euclidean distance to the nearest point of G, plus G to P; `squared`: squared distances | ActionMesh `chamfer.py`; PyTorch3D |
//! | [`depth_error`] | mean abs z difference over pixels hit in both | numpy |
//! | [`normal_consistency`] | mean abs cos (or signed) over pixels hit in both | numpy (Occupancy Networks) |
//! | [`silhouette_iou`] | intersection over union of the hit masks (1 when both are empty) | numpy |

pub mod amplitude;
pub mod grid;
mod ssim;
pub mod visible;

pub use ssim::{ssim, SsimMode};
pub use visible::{visible_chamfer, Points};

use grid::PointGrid;
use rhpipe_geometry::Vec3;

/// The most PSNR a view can score in evaluation: 80 dB, what piq's `psnr` (which adds 1e-8
/// to the MSE) gives two identical images at data range 1. An identical render (an
/// expression equal to its neutral, scored for `identity`) is then 80 dB, not `inf`, and
/// one such view cannot make a method's mean `inf`. Below it (an RMS difference above 1e-4,
/// a fortieth of one 8-bit step) PSNR is scikit-image's, unchanged.
pub const PSNR_CEILING_DB: f64 = 80.0;

/// [`psnr`] capped at [`PSNR_CEILING_DB`].
pub fn psnr_capped(a: &[Vec3], b: &[Vec3]) -> f64 {
    psnr(a, b).min(PSNR_CEILING_DB)
}

pub fn psnr(a: &[Vec3], b: &[Vec3]) -> f64 {
    let mut sum = 0.0f64;
    for (x, y) in a.iter().zip(b) {
        for c in 0..3 {
            let d = f64::from(x[c]) - f64::from(y[c]);
            sum += d * d;
        }
    }
    let mse = sum / (3 * a.len().max(1)) as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

/// Visible Chamfer distance between two point sets; `None` if either is empty.
pub fn chamfer(p: &[Vec3], g: &[Vec3], squared: bool) -> Option<f64> {
    use rayon::prelude::*;
    if p.is_empty() || g.is_empty() {
        return None;
    }
    let one_way = |from: &[Vec3], to: &[Vec3]| -> f64 {
        let grid = PointGrid::new(to);
        let distances: Vec<f64> = from
            .par_iter()
            .map(|q| {
                let d2 = grid.nearest_squared(*q).unwrap_or(0.0);
                if squared {
                    d2
                } else {
                    d2.sqrt()
                }
            })
            .collect();
        distances.iter().sum::<f64>() / from.len() as f64
    };
    Some(one_way(p, g) + one_way(g, p))
}

/// Mean |z_pred - z_target| over pixels hit in both; `None` if there are none.
pub fn depth_error(pred: &[f32], target: &[f32], hit_pred: &[bool], hit_target: &[bool]) -> Option<f64> {
    mean_over_both(hit_pred, hit_target, |i| (f64::from(pred[i]) - f64::from(target[i])).abs())
}

/// Mean |cos| (or signed cos) between unit normals over pixels hit in both.
pub fn normal_consistency(
    pred: &[Vec3],
    target: &[Vec3],
    hit_pred: &[bool],
    hit_target: &[bool],
    signed: bool,
) -> Option<f64> {
    mean_over_both(hit_pred, hit_target, |i| {
        let cos: f64 = (0..3).map(|k| f64::from(pred[i][k]) * f64::from(target[i][k])).sum();
        if signed {
            cos
        } else {
            cos.abs()
        }
    })
}

fn mean_over_both(a: &[bool], b: &[bool], value: impl Fn(usize) -> f64) -> Option<f64> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for i in 0..a.len().min(b.len()) {
        if a[i] && b[i] {
            sum += value(i);
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// |A and B| / |A or B| of the hit masks (1 when both are empty).
pub fn silhouette_iou(a: &[bool], b: &[bool]) -> f64 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (x, y) in a.iter().zip(b) {
        inter += usize::from(*x && *y);
        union += usize::from(*x || *y);
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}
