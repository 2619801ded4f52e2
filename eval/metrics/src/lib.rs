//! The metrics of `../shared/PROTOCOL.md`, on rendered views (row-major, top-left first).
//! Every function here has a golden test against its reference implementation
//! (`tests/golden/make_golden.py`: scikit-image, a numpy port of the 3DGS SSIM, scipy's
//! cKDTree, numpy). Sums are in f64 in a fixed order, so results do not depend on threads.
//!
//! | metric | definition | reference |
//! |---|---|---|
//! | [`psnr`] | `10 log10(1 / MSE)` over all pixels and 3 channels, data range 1; `inf` when equal | 3DGS `psnr`, skimage `peak_signal_noise_ratio(data_range=1)` |
//! | [`ssim`] `Gs3d` | 11-tap Gaussian (sigma 1.5), zero padding 5 ("same" map), C1 = 0.01², C2 = 0.03², population covariance, mean over H W C | 3DGS `loss_utils.ssim` |
//! | [`ssim`] `Skimage` | the same window, the 5-pixel border cropped (valid region) | skimage `structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=-1)` |
//! | [`chamfer`] | mean over P of the Euclidean distance to the nearest point of G, plus G to P; `squared`: squared distances | ActionMesh `chamfer.py`; PyTorch3D |
//! | [`depth_error`] | mean abs z difference over pixels hit in both | numpy |
//! | [`normal_consistency`] | mean abs cos (or signed) over pixels hit in both | numpy (Occupancy Networks) |
//! | [`silhouette_iou`] | intersection over union of the hit masks (1 when both are empty) | numpy |

pub mod amplitude;

use rhpipe_geometry::kdtree::KdTree;
use rhpipe_geometry::Vec3;

/// SSIM conventions (`evaluate.ssim_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SsimMode {
    /// 3DGS / GaussianAvatars (the primary one).
    #[serde(rename = "3dgs")]
    Gs3d,
    Skimage,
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

const SSIM_RADIUS: usize = 5;

fn gaussian_taps() -> [f64; 2 * SSIM_RADIUS + 1] {
    let sigma = 1.5f64;
    let mut taps: [f64; 2 * SSIM_RADIUS + 1] = std::array::from_fn(|i| {
        let x = i as f64 - SSIM_RADIUS as f64;
        (-(x * x) / (2.0 * sigma * sigma)).exp()
    });
    let total: f64 = taps.iter().sum();
    taps.iter_mut().for_each(|t| *t /= total);
    taps
}

/// Separable Gaussian filtering of several planes at once, zero outside the image
/// ("same" size): the 2-D window is the outer product of the 1-D taps.
fn filter_planes<const P: usize>(planes: &[[f64; P]], width: usize, height: usize) -> Vec<[f64; P]> {
    use rayon::prelude::*;
    let taps = gaussian_taps();
    let r = SSIM_RADIUS as isize;
    let mut horizontal = vec![[0.0f64; P]; width * height];
    horizontal.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        for (x, out) in row.iter_mut().enumerate() {
            for (k, t) in taps.iter().enumerate() {
                let xs = x as isize + k as isize - r;
                if xs >= 0 && (xs as usize) < width {
                    let v = &planes[y * width + xs as usize];
                    for p in 0..P {
                        out[p] += t * v[p];
                    }
                }
            }
        }
    });
    let mut out = vec![[0.0f64; P]; width * height];
    out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        for (k, t) in taps.iter().enumerate() {
            let ys = y as isize + k as isize - r;
            if ys >= 0 && (ys as usize) < height {
                let src = &horizontal[ys as usize * width..(ys as usize + 1) * width];
                for (o, v) in row.iter_mut().zip(src) {
                    for p in 0..P {
                        o[p] += t * v[p];
                    }
                }
            }
        }
    });
    out
}

/// SSIM of two RGB images of `width x height` (values in [0, 1]).
pub fn ssim(a: &[Vec3], b: &[Vec3], width: usize, height: usize, mode: SsimMode) -> f64 {
    let (c1, c2) = (0.01f64 * 0.01, 0.03f64 * 0.03);
    let (x0, x1, y0, y1) = match mode {
        SsimMode::Gs3d => (0, width, 0, height),
        SsimMode::Skimage => (SSIM_RADIUS, width.saturating_sub(SSIM_RADIUS), SSIM_RADIUS, height.saturating_sub(SSIM_RADIUS)),
    };
    let mut total = 0.0f64;
    for c in 0..3 {
        // Planes: x, y, x², y², xy.
        let planes: Vec<[f64; 5]> = a
            .iter()
            .zip(b)
            .map(|(p, q)| {
                let (x, y) = (f64::from(p[c]), f64::from(q[c]));
                [x, y, x * x, y * y, x * y]
            })
            .collect();
        let f = filter_planes(&planes, width, height);
        let mut sum = 0.0f64;
        for yy in y0..y1 {
            for xx in x0..x1 {
                let [mx, my, mxx, myy, mxy] = f[yy * width + xx];
                let (vx, vy, vxy) = (mxx - mx * mx, myy - my * my, mxy - mx * my);
                sum += ((2.0 * mx * my + c1) * (2.0 * vxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2));
            }
        }
        total += sum / ((x1 - x0) * (y1 - y0)).max(1) as f64;
    }
    total / 3.0
}

/// Visible Chamfer distance between two point sets; `None` if either is empty.
pub fn chamfer(p: &[Vec3], g: &[Vec3], squared: bool) -> Option<f64> {
    use rayon::prelude::*;
    if p.is_empty() || g.is_empty() {
        return None;
    }
    let one_way = |from: &[Vec3], to: &[Vec3]| -> f64 {
        let tree = KdTree::new(to);
        let distances: Vec<f64> = from
            .par_iter()
            .map(|q| {
                let (i, _) = tree.nearest(*q).unwrap_or((0, 0.0));
                let t = to[i as usize];
                let d2: f64 = (0..3).map(|k| (f64::from(q[k]) - f64::from(t[k])).powi(2)).sum();
                if squared { d2 } else { d2.sqrt() }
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
pub fn normal_consistency(pred: &[Vec3], target: &[Vec3], hit_pred: &[bool], hit_target: &[bool], signed: bool) -> Option<f64> {
    mean_over_both(hit_pred, hit_target, |i| {
        let cos: f64 = (0..3).map(|k| f64::from(pred[i][k]) * f64::from(target[i][k])).sum();
        if signed { cos } else { cos.abs() }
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
    if union == 0 { 1.0 } else { inter as f64 / union as f64 }
}
