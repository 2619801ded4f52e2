//! Coefficient vectors for g_ψ's training and held-out scoring: sparse combinations of ARKit
//! coefficients (a face does a few things at once), often both sides together, seeded.

use crate::arkit::{self, Coefficients, RIG_COEFFICIENTS};
use rhpipe_geometry::rng::Rng;

/// At most this many coefficients are active in a sampled vector (besides mirrored ones).
pub const MAX_ACTIVE: usize = 4;

/// One sampled vector: 0–[`MAX_ACTIVE`] coefficients uniform in [0, 1], each with its other
/// side at a nearby value half of the time; `tongueOut` stays 0 (the rig has none).
pub fn sample(rng: &mut Rng) -> Coefficients {
    let mut c = [0.0f32; 52];
    let active = rng.below(MAX_ACTIVE + 1);
    for _ in 0..active {
        let i = rng.below(RIG_COEFFICIENTS);
        let v = rng.unit();
        c[i] = v;
        let other = arkit::mirror(i);
        if other != i && rng.unit() < 0.5 {
            c[other] = (v + rng.range(-0.1, 0.1)).clamp(0.0, 1.0);
        }
    }
    c
}

/// `count` vectors of stream `stream` of `seed` (training and held-out use other streams).
pub fn samples(seed: u64, stream: u64, count: usize) -> Vec<Coefficients> {
    let mut rng = Rng::new(seed, stream);
    (0..count).map(|_| sample(&mut rng)).collect()
}

/// The stream of held-out vectors (training draws from stream 0).
pub const HELD_OUT_STREAM: u64 = 1;
