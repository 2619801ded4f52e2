//! A take retargeted: per frame the vocabulary weights (g_ψ or the mapping) and the head's
//! rotation relative to the zero frame, optionally smoothed. A per-frame function with no
//! optimisation: what runs live on a tracker's stream.

use crate::arkit::Coefficients;
use crate::mapping::Mapping;
use crate::mlp::Mlp;
use crate::pose::{self, Quat};
use crate::take::Take;

/// What turns coefficients into vocabulary weights.
pub enum Weighting {
    /// The semantic mapping alone (`model=none`).
    Mapping(Mapping),
    /// g_ψ (its outputs are the mapping's targets).
    Model { mapping: Mapping, mlp: Mlp },
}

impl Weighting {
    pub fn targets(&self) -> &[String] {
        match self {
            Weighting::Mapping(m) | Weighting::Model { mapping: m, .. } => &m.targets,
        }
    }

    pub fn weights_into(&self, c: &Coefficients, out: &mut [f32]) {
        match self {
            Weighting::Mapping(m) => m.weights_into(c, out),
            Weighting::Model { mlp, .. } => mlp.weights_into(c, out),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Performance {
    pub targets: Vec<String>,
    pub times: Vec<f32>,
    /// One row per frame, one weight per target.
    pub weights: Vec<Vec<f32>>,
    /// The head relative to the zero frame, when the take has a pose.
    pub rotations: Option<Vec<Quat>>,
}

#[derive(Debug, Clone, Copy)]
pub struct Options {
    /// The frame whose head pose is the character's rest pose.
    pub pose_zero: usize,
    /// Seconds of an exponential moving average (causal, frame-rate independent: each frame
    /// moves `1 - exp(-dt / smoothing)` of the way); 0 is none.
    pub smoothing: f32,
}

/// Retargets `take`: an error only for a `pose_zero` past its last frame.
pub fn perform(take: &Take, weighting: &Weighting, options: Options) -> Result<Performance, String> {
    let n = take.frames.len();
    if options.pose_zero >= n {
        return Err(format!("pose_zero={}: the take has {n} frames", options.pose_zero));
    }
    let targets = weighting.targets().to_vec();
    let mut weights = Vec::with_capacity(n);
    let mut row = vec![0.0f32; targets.len()];
    let zero = take.frames[options.pose_zero].head;
    let mut rotations: Option<Vec<Quat>> = zero.map(|_| Vec::with_capacity(n));
    for (i, frame) in take.frames.iter().enumerate() {
        weighting.weights_into(&frame.coefficients, &mut row);
        let rotation = zero.zip(frame.head).map(|(z, h)| pose::relative_to(h, z));
        let keep = if i == 0 || options.smoothing <= 0.0 {
            0.0
        } else {
            (-(frame.time - take.frames[i - 1].time) / options.smoothing).exp()
        };
        let smoothed: Vec<f32> = match weights.last() {
            Some(previous) if keep > 0.0 => {
                row.iter().zip(previous).map(|(w, p): (&f32, &f32)| keep * p + (1.0 - keep) * w).collect()
            }
            _ => row.clone(),
        };
        weights.push(smoothed);
        if let (Some(rotations), Some(r)) = (rotations.as_mut(), rotation) {
            let r = match rotations.last() {
                Some(p) if keep > 0.0 => nlerp(*p, r, 1.0 - keep),
                _ => r,
            };
            rotations.push(r);
        }
    }
    Ok(Performance { targets, times: take.frames.iter().map(|f| f.time).collect(), weights, rotations })
}

/// Normalised linear interpolation from `a` towards `b` (the short way).
fn nlerp(a: Quat, b: Quat, t: f32) -> Quat {
    let sign = if a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() < 0.0 { -1.0 } else { 1.0 };
    let q: Quat = std::array::from_fn(|k| (1.0 - t) * a[k] + t * sign * b[k]);
    let n = q.iter().map(|c| c * c).sum::<f32>().sqrt();
    q.map(|c| c / n)
}
