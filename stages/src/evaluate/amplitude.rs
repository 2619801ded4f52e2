//! Local amplitude: the reference expression's renders kept at their candidate pixels.

use super::*;

/// A render kept at a few pixels: hits, depths and colours, what local amplitude reads.
pub(super) struct KeptMaps {
    pub(super) hit: Vec<bool>,
    pub(super) depth: Vec<f32>,
    pub(super) rgb: Vec<Vec3>,
}

impl KeptMaps {
    pub(super) fn of(frame: &Frame, pixels: &[u32]) -> KeptMaps {
        let at = |i: &u32| *i as usize;
        KeptMaps {
            hit: pixels.iter().map(|i| frame.hit[at(i)]).collect(),
            depth: pixels.iter().map(|i| frame.depth[at(i)]).collect(),
            rgb: pixels.iter().map(|i| frame.rgb[at(i)]).collect(),
        }
    }

    pub(super) fn maps(&self) -> Maps<'_> {
        Maps { hit: &self.hit, depth: &self.depth, rgb: &self.rgb }
    }
}

/// The reference expression's renders as every other expression's local amplitude reads
/// them, kept for the whole identity: per view, only at the pixels the target's reference
/// render hits that can be in a region ([`region_candidates`]) — no other pixel can be
/// active (`amplitude_at`) — the target's and each method's hits, depths and colours (~17
/// of a frame's ~41 bytes, at a few percent of its pixels), so what an identity keeps per
/// method stays small.
pub(super) struct Reference {
    /// Per view, the pixels the target's reference render hits that can be in a region.
    pub(super) pixels: Vec<Vec<u32>>,
    pub(super) target: Vec<KeptMaps>,
    /// Per method (`None` until its reference render was scored).
    pub(super) methods: Vec<Option<Vec<KeptMaps>>>,
}

impl Reference {
    pub(super) fn new(target: &[Frame], candidates: &[Vec<bool>], methods: usize) -> Reference {
        let pixels: Vec<Vec<u32>> = target
            .iter()
            .zip(candidates)
            .map(|(f, can)| (0..f.hit.len() as u32).filter(|&i| f.hit[i as usize] && can[i as usize]).collect())
            .collect();
        let target = target.iter().zip(&pixels).map(|(f, p)| KeptMaps::of(f, p)).collect();
        Reference { pixels, target, methods: (0..methods).map(|_| None).collect() }
    }

    pub(super) fn keep_method(&mut self, method: usize, pred: &[Frame]) {
        self.methods[method] = Some(pred.iter().zip(&self.pixels).map(|(f, p)| KeptMaps::of(f, p)).collect());
    }

    /// Local amplitude of `method` against the reference expression, per region and kind
    /// (the `AMPLITUDE_COLUMNS` order), pooled over the views: each view's means weighted
    /// by its active pixels. `None` when the method has no reference render.
    pub(super) fn local_amplitudes(
        &self,
        config: &EvaluateConfig,
        method: usize,
        regions: &[Vec<Vec<bool>>; 2],
        target: &[Frame],
        pred: &[Frame],
    ) -> Option<[Option<f64>; 8]> {
        let pred_ref = self.methods[method].as_ref()?;
        let mut amplitudes = [None; 8];
        for (r, region) in regions.iter().enumerate() {
            let kinds = [
                (Change::Depth, config.amplitude_tau_depth, Amplitude::TargetDepth, Amplitude::PredDepth),
                (Change::Rgb, config.amplitude_tau_rgb, Amplitude::TargetRgb, Amplitude::PredRgb),
            ];
            for (kind, tau, target_slot, pred_slot) in kinds {
                let (mut n, mut at, mut ap) = (0usize, 0.0f64, 0.0f64);
                for v in 0..target.len() {
                    let a = amplitude_at(
                        &self.pixels[v],
                        &region[v],
                        &self.target[v].maps(),
                        &maps(&target[v]),
                        &pred_ref[v].maps(),
                        &maps(&pred[v]),
                        kind,
                        tau,
                    );
                    n += a.active_pixels;
                    at += a.target * a.active_pixels as f64;
                    ap += a.predicted * a.active_pixels as f64;
                }
                if n > 0 {
                    amplitudes[target_slot.slot(r)] = Some(at / n as f64);
                    amplitudes[pred_slot.slot(r)] = Some(ap / n as f64);
                }
            }
        }
        Some(amplitudes)
    }
}
