//! Per-anchor transforms as tensors (scale, rotation, translation about the anchor), their
//! composition and linear blend skinning, and the tensor <-> f32 conversions.

use tch::{Device, Kind, Tensor};

/// Per-anchor transforms as tensors: scale (K), rotation (K, 3, 3), translation (K, 3),
/// `phi(q) = s R (q - a) + a + t`.
pub struct Transforms {
    pub scale: Tensor,
    pub rotation: Tensor,
    pub translation: Tensor,
}

impl Transforms {
    pub fn identity(anchors: i64, device: Device) -> Transforms {
        Transforms {
            scale: Tensor::ones([anchors], (Kind::Float, device)),
            rotation: Tensor::eye(3, (Kind::Float, device)).unsqueeze(0).repeat([anchors, 1, 1]),
            translation: Tensor::zeros([anchors, 3], (Kind::Float, device)),
        }
    }

    /// `residual ∘ self`, as `rhpipe_motion::PivotedSimilarity::then`.
    pub fn then(&self, residual: &Transforms) -> Transforms {
        Transforms {
            scale: &self.scale * &residual.scale,
            rotation: residual.rotation.matmul(&self.rotation),
            translation: &self.translation + &residual.translation,
        }
    }

    /// Back to the motion crate's f64 transforms (row-major rotation).
    pub fn to_similarities(&self) -> Vec<rhpipe_motion::PivotedSimilarity> {
        let (s, r, t) = (to_vec(&self.scale), to_vec(&self.rotation), to_vec(&self.translation));
        (0..s.len())
            .map(|k| rhpipe_motion::PivotedSimilarity {
                scale: f64::from(s[k]),
                rotation: std::array::from_fn(|i| std::array::from_fn(|j| f64::from(r[k * 9 + i * 3 + j]))),
                translation: std::array::from_fn(|i| f64::from(t[k * 3 + i])),
            })
            .collect()
    }

    /// Linear blend skinning of `queries` (N, 3) by their (N, K') anchor indices and
    /// weights: `q + sum_k w (s R (q - a) - (q - a) + t)`.
    pub fn deform(&self, anchors: &Tensor, queries: &Tensor, index: &Tensor, weights: &Tensor) -> Tensor {
        let (n, kk) = (index.size()[0], index.size()[1]);
        let flat = index.view([-1]);
        let d = queries.unsqueeze(1) - anchors.index_select(0, &flat).view([n, kk, 3]);
        let rotated = self.rotation.index_select(0, &flat).view([n, kk, 3, 3]).matmul(&d.unsqueeze(-1)).squeeze_dim(-1);
        let moved = rotated * self.scale.index_select(0, &flat).view([n, kk, 1]) - &d
            + self.translation.index_select(0, &flat).view([n, kk, 3]);
        queries + (moved * weights.unsqueeze(-1)).sum_dim_intlist(1, false, Kind::Float)
    }
}

pub fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).contiguous().view([-1])).unwrap_or_default()
}

pub fn tensor(values: &[f32], shape: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(values).view(shape).to_device(device)
}

/// Unit quaternions (w, x, y, z) (K, 4) -> rotation matrices (K, 3, 3).
pub(super) fn rotation_matrices(q: &Tensor) -> Tensor {
    let (w, x, y, z) = (q.select(1, 0), q.select(1, 1), q.select(1, 2), q.select(1, 3));
    let one = Tensor::ones_like(&w);
    let rows = [
        &one - (&y * &y + &z * &z) * 2.0,
        (&x * &y - &w * &z) * 2.0,
        (&x * &z + &w * &y) * 2.0,
        (&x * &y + &w * &z) * 2.0,
        &one - (&x * &x + &z * &z) * 2.0,
        (&y * &z - &w * &x) * 2.0,
        (&x * &z - &w * &y) * 2.0,
        (&y * &z + &w * &x) * 2.0,
        &one - (&x * &x + &y * &y) * 2.0,
    ];
    Tensor::stack(&rows, 1).view([-1, 3, 3])
}
