//! Local amplitude (paper appendix, "Local Amplitude Analysis"; PROTOCOL.md): how much of
//! the target's local change between a reference expression and the target expression a
//! method reproduces, inside a semantic region, per view.
//!
//! Active pixels: inside the region mask, hit in all four renders, where the ground-truth
//! change (|depth| or mean |RGB| L1 over the channels) exceeds the threshold tau.
//! `A_target` = mean ground-truth change over the active pixels, `A_pred` = mean change
//! between the method's reference and its prediction over the same pixels; the reported
//! value is `100 A_pred / A_target`.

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

fn change(a: &Maps, b: &Maps, i: usize, kind: Change) -> f64 {
    match kind {
        Change::Depth => (f64::from(a.depth[i]) - f64::from(b.depth[i])).abs(),
        Change::Rgb => (0..3).map(|c| (f64::from(a.rgb[i][c]) - f64::from(b.rgb[i][c])).abs()).sum::<f64>() / 3.0,
    }
}

/// The amplitude of one (region, view) for one kind of change.
pub fn amplitude(region: &[bool], truth_reference: &Maps, truth_target: &Maps, pred_reference: &Maps, pred_target: &Maps, kind: Change, tau: f64) -> Amplitude {
    let (mut n, mut target, mut predicted) = (0usize, 0.0f64, 0.0f64);
    for i in 0..region.len() {
        if !(region[i] && truth_reference.hit[i] && truth_target.hit[i] && pred_reference.hit[i] && pred_target.hit[i]) {
            continue;
        }
        let t = change(truth_reference, truth_target, i, kind);
        if t > tau {
            n += 1;
            target += t;
            predicted += change(pred_reference, pred_target, i, kind);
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
        let full = amplitude(&region, &m(&r, &hit, &rgb), &m(&t, &hit, &rgb), &m(&r, &hit, &rgb), &m(&t, &hit, &rgb), Change::Depth, 0.05);
        assert_eq!(full.active_pixels, 2, "pixel 1 does not change, pixel 3 is outside the region");
        assert!((full.percent().unwrap() - 100.0).abs() < 1e-9);
        let h = amplitude(&region, &m(&r, &hit, &rgb), &m(&t, &hit, &rgb), &m(&r, &hit, &rgb), &m(&half, &hit, &rgb), Change::Depth, 0.05);
        assert!((h.percent().unwrap() - 50.0).abs() < 1e-4);
        let none = amplitude(&region, &m(&r, &hit, &rgb), &m(&r, &hit, &rgb), &m(&r, &hit, &rgb), &m(&t, &hit, &rgb), Change::Depth, 0.05);
        assert_eq!(none.percent(), None);
    }
}
