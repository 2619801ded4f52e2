//! Local amplitude (paper appendix, "Local Amplitude Analysis"; PROTOCOL.md): how much of
//! the target's local change between a reference expression and the target expression a
//! method reproduces, inside a semantic region, per view.
//!
//! "The active region is defined from the target pair, i.e., the local image-space changes
//! between the GT neutral and GT target meshes inside the SAM3 semantic region": active
//! pixels are inside the region mask, hit in both ground-truth renders, where the
//! ground-truth change (|depth|, or the mean over channels of |RGB| L1) exceeds the threshold
//! tau — the same pixels, and the same `A_target`, for every method.
//! `A_target` = mean ground-truth change over the active pixels; `A_pred` = mean change
//! between the method's reference and its prediction over the same pixels, where a pixel
//! that either of the method's renders misses has no depth change (there is no depth to
//! compare) and its RGB change is taken between the rendered colours (the background where
//! the render misses). The reported value is `100 A_pred / A_target`.

use rhpipe_geometry::Vec3;

/// One render's buffers (the four renders of an amplitude measurement).
pub struct Maps<'a> {
    pub hit: &'a [bool],
    pub depth: &'a [f32],
    pub rgb: &'a [Vec3],
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Amplitude {
    pub active_pixels: usize,
    pub target: f64,
    pub predicted: f64,
}

impl Amplitude {
    /// `100 A_pred / A_target`; `None` without active pixels.
    pub fn percent(&self) -> Option<f64> {
        (self.active_pixels > 0 && self.target > 0.0).then(|| 100.0 * self.predicted / self.target)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Change {
    Depth,
    Rgb,
}

/// The change at pixel `i` of `b` from entry `ka` of `a` (the same pixel, where `a` is kept
/// at a few pixels only).
fn change(a: &Maps, ka: usize, b: &Maps, i: usize, kind: Change) -> f64 {
    match kind {
        Change::Depth => (f64::from(a.depth[ka]) - f64::from(b.depth[i])).abs(),
        Change::Rgb => (0..3).map(|c| (f64::from(a.rgb[ka][c]) - f64::from(b.rgb[i][c])).abs()).sum::<f64>() / 3.0,
    }
}

/// The amplitude of one (region, view) for one kind of change.
pub fn amplitude(
    region: &[bool],
    truth_reference: &Maps,
    truth_target: &Maps,
    pred_reference: &Maps,
    pred_target: &Maps,
    kind: Change,
    tau: f64,
) -> Amplitude {
    accumulate(
        (0..region.len()).map(|i| (i, i)),
        region,
        truth_reference,
        truth_target,
        pred_reference,
        pred_target,
        kind,
        tau,
    )
}

/// [`amplitude`] with both reference renders kept at `pixels` only (increasing; entry k of
/// `truth_reference` and `pred_reference` is pixel `pixels[k]`). When `pixels` holds every
/// pixel that can be active — in the region and hit by the ground-truth reference render —
/// the value is [`amplitude`]'s, to the bit: the same pixels are summed in the same order.
/// An evaluation keeps its reference expression's renders this way for all its expressions.
#[allow(clippy::too_many_arguments)]
pub fn amplitude_at(
    pixels: &[u32],
    region: &[bool],
    truth_reference: &Maps,
    truth_target: &Maps,
    pred_reference: &Maps,
    pred_target: &Maps,
    kind: Change,
    tau: f64,
) -> Amplitude {
    accumulate(
        pixels.iter().enumerate().map(|(k, &i)| (k, i as usize)),
        region,
        truth_reference,
        truth_target,
        pred_reference,
        pred_target,
        kind,
        tau,
    )
}

/// Sums over `(reference entry, pixel)` pairs in pixel order.
#[allow(clippy::too_many_arguments)]
fn accumulate(
    pixels: impl Iterator<Item = (usize, usize)>,
    region: &[bool],
    truth_reference: &Maps,
    truth_target: &Maps,
    pred_reference: &Maps,
    pred_target: &Maps,
    kind: Change,
    tau: f64,
) -> Amplitude {
    let (mut n, mut target, mut predicted) = (0usize, 0.0f64, 0.0f64);
    for (k, i) in pixels {
        if !(region[i] && truth_reference.hit[k] && truth_target.hit[i]) {
            continue;
        }
        let t = change(truth_reference, k, truth_target, i, kind);
        if t > tau {
            n += 1;
            target += t;
            let both_hit = pred_reference.hit[k] && pred_target.hit[i];
            predicted +=
                if both_hit || kind == Change::Rgb { change(pred_reference, k, pred_target, i, kind) } else { 0.0 };
        }
    }
    let mean = |s: f64| if n > 0 { s / n as f64 } else { 0.0 };
    Amplitude { active_pixels: n, target: mean(target), predicted: mean(predicted) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_half_and_none() {
        let region = vec![true, true, true, false];
        let hit = vec![true; 4];
        let rgb = vec![[0.0; 3]; 4];
        let depth = |d: [f32; 4]| d.to_vec();
        let (r, t) = (depth([1.0, 1.0, 1.0, 1.0]), depth([1.2, 1.0, 1.4, 2.0]));
        let half = depth([1.1, 1.0, 1.2, 1.0]);
        fn m<'a>(d: &'a [f32], hit: &'a [bool], rgb: &'a [Vec3]) -> Maps<'a> {
            Maps { hit, depth: d, rgb }
        }
        let full = amplitude(
            &region,
            &m(&r, &hit, &rgb),
            &m(&t, &hit, &rgb),
            &m(&r, &hit, &rgb),
            &m(&t, &hit, &rgb),
            Change::Depth,
            0.05,
        );
        assert_eq!(full.active_pixels, 2, "pixel 1 does not change, pixel 3 is outside the region");
        assert!((full.percent().unwrap() - 100.0).abs() < 1e-9);
        let h = amplitude(
            &region,
            &m(&r, &hit, &rgb),
            &m(&t, &hit, &rgb),
            &m(&r, &hit, &rgb),
            &m(&half, &hit, &rgb),
            Change::Depth,
            0.05,
        );
        assert!((h.percent().unwrap() - 50.0).abs() < 1e-4);
        let none = amplitude(
            &region,
            &m(&r, &hit, &rgb),
            &m(&r, &hit, &rgb),
            &m(&r, &hit, &rgb),
            &m(&t, &hit, &rgb),
            Change::Depth,
            0.05,
        );
        assert_eq!(none.percent(), None);
    }

    /// The active pixels and A_target come from the ground-truth pair alone; a prediction
    /// that misses an active pixel counts no depth change there, and its RGB change is taken
    /// against the background it renders. Values computed by hand.
    #[test]
    fn the_target_pair_alone_defines_the_active_pixels() {
        let region = vec![true; 4];
        let hit = vec![true; 4];
        let pred_hit = vec![true, false, true, true];
        let (r, t) = (vec![1.0f32, 1.0, 1.0, 1.0], vec![1.3f32, 1.2, 1.0, 1.1]);
        let pred_t = vec![1.15f32, 0.0, 1.0, 1.1];
        let black = vec![[0.0f32; 3]; 4];
        let truth_rgb = vec![[0.6f32, 0.3, 0.0], [0.3, 0.3, 0.3], [0.0; 3], [0.0; 3]];
        let pred_rgb = vec![[0.3f32, 0.0, 0.0], [0.0; 3], [0.0; 3], [0.0; 3]];
        let truth_ref = Maps { hit: &hit, depth: &r, rgb: &black };
        let truth_target = Maps { hit: &hit, depth: &t, rgb: &truth_rgb };
        let pred_ref = Maps { hit: &hit, depth: &r, rgb: &black };
        let pred_target = Maps { hit: &pred_hit, depth: &pred_t, rgb: &pred_rgb };
        // Depth: pixels 0, 1, 3 change by more than 0.05 (0.3, 0.2, 0.1): A_target = 0.2.
        // The prediction: 0.15 at pixel 0, pixel 1 missed (no depth change), 0.1 at pixel 3.
        let depth = amplitude(&region, &truth_ref, &truth_target, &pred_ref, &pred_target, Change::Depth, 0.05);
        assert_eq!(depth.active_pixels, 3);
        assert!((depth.target - 0.2).abs() < 1e-6 && (depth.predicted - 0.25 / 3.0).abs() < 1e-6, "{depth:?}");
        // The same truth against a prediction that renders every pixel: the same A_target.
        let all = Maps { hit: &hit, depth: &pred_t, rgb: &pred_rgb };
        assert_eq!(
            amplitude(&region, &truth_ref, &truth_target, &pred_ref, &all, Change::Depth, 0.05).target,
            depth.target
        );
        // RGB (mean |L1| over channels): truth 0.3 at pixel 0 and 0.3 at pixel 1, 0 elsewhere
        // (below tau); the prediction 0.1 at pixel 0 and 0 at pixel 1 (black background).
        let rgb = amplitude(&region, &truth_ref, &truth_target, &pred_ref, &pred_target, Change::Rgb, 0.05);
        assert_eq!(rgb.active_pixels, 2);
        assert!((rgb.target - 0.3).abs() < 1e-6 && (rgb.predicted - 0.05).abs() < 1e-6, "{rgb:?}");
        assert!((rgb.percent().unwrap() - 100.0 * 0.05 / 0.3).abs() < 1e-4);
    }

    /// Kept at the pixels the ground-truth reference hits, the references give the same bits.
    #[test]
    fn references_kept_at_their_hits_give_the_same_bits() {
        let n = 97;
        let wave = |k: usize, a: f32| (k as f32 * a).sin() * 0.5 + 1.0;
        let hit_ref: Vec<bool> = (0..n).map(|i| i % 3 != 0).collect();
        let hit_other: Vec<bool> = (0..n).map(|i| i % 5 != 1).collect();
        let region: Vec<bool> = (0..n).map(|i| i % 7 != 2).collect();
        let depth = |a: f32| (0..n).map(|i| wave(i, a)).collect::<Vec<f32>>();
        let rgb = |a: f32| (0..n).map(|i| [wave(i, a), wave(i, a + 0.3), wave(i, a * 2.0)]).collect::<Vec<Vec3>>();
        let (dr, dt, dpr, dpt) = (depth(0.1), depth(0.37), depth(0.11), depth(0.29));
        let (cr, ct, cpr, cpt) = (rgb(0.2), rgb(0.5), rgb(0.21), rgb(0.44));
        let truth_ref = Maps { hit: &hit_ref, depth: &dr, rgb: &cr };
        let truth_target = Maps { hit: &hit_other, depth: &dt, rgb: &ct };
        let pred_ref = Maps { hit: &hit_other, depth: &dpr, rgb: &cpr };
        let pred_target = Maps { hit: &hit_ref, depth: &dpt, rgb: &cpt };
        let pixels: Vec<u32> = (0..n as u32).filter(|&i| hit_ref[i as usize]).collect();
        let keep = |m: &Maps| -> (Vec<bool>, Vec<f32>, Vec<Vec3>) {
            (
                pixels.iter().map(|&i| m.hit[i as usize]).collect(),
                pixels.iter().map(|&i| m.depth[i as usize]).collect(),
                pixels.iter().map(|&i| m.rgb[i as usize]).collect(),
            )
        };
        let (kt, kp) = (keep(&truth_ref), keep(&pred_ref));
        let (kept_truth, kept_pred) =
            (Maps { hit: &kt.0, depth: &kt.1, rgb: &kt.2 }, Maps { hit: &kp.0, depth: &kp.1, rgb: &kp.2 });
        for kind in [Change::Depth, Change::Rgb] {
            let full = amplitude(&region, &truth_ref, &truth_target, &pred_ref, &pred_target, kind, 0.05);
            let kept = amplitude_at(&pixels, &region, &kept_truth, &truth_target, &kept_pred, &pred_target, kind, 0.05);
            assert!(full.active_pixels > 10, "{full:?}");
            assert_eq!(
                (full.active_pixels, full.target.to_bits(), full.predicted.to_bits()),
                (kept.active_pixels, kept.target.to_bits(), kept.predicted.to_bits())
            );
        }
    }
}
