//! Similarity transforms `x -> s R x + t` (rigid when `s = 1`) and their least-squares fit
//! to point pairs (Horn's closed form with weights, via the quaternion eigenproblem).

use crate::Vec3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    /// Row-major rotation.
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl Default for Similarity {
    fn default() -> Self {
        Similarity::IDENTITY
    }
}

impl Similarity {
    pub const IDENTITY: Similarity =
        Similarity { scale: 1.0, rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], translation: [0.0; 3] };

    /// Centres the box `(lo, hi)` at the origin and scales its largest side to `across` (a
    /// flat box is only centred).
    pub fn fitting_box((lo, hi): (Vec3, Vec3), across: f64) -> Similarity {
        let extent = (0..3).map(|k| f64::from(hi[k] - lo[k])).fold(0.0, f64::max);
        let scale = if extent > 0.0 { across / extent } else { 1.0 };
        let centre: [f64; 3] = std::array::from_fn(|k| (f64::from(lo[k]) + f64::from(hi[k])) / 2.0);
        Similarity { scale, translation: centre.map(|c| -scale * c), ..Similarity::IDENTITY }
    }

    pub fn apply(&self, p: Vec3) -> Vec3 {
        let p = p.map(f64::from);
        let r = &self.rotation;
        let mut out = [0.0f32; 3];
        for i in 0..3 {
            out[i] = (self.scale * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]) + self.translation[i]) as f32;
        }
        out
    }

    /// `self` after `first`: `x -> self(first(x))`.
    pub fn after(&self, first: &Similarity) -> Similarity {
        let mut rotation = [[0.0; 3]; 3];
        for (i, row) in rotation.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|k| self.rotation[i][k] * first.rotation[k][j]).sum();
            }
        }
        let t = first.translation;
        let mut translation = [0.0; 3];
        for (i, v) in translation.iter_mut().enumerate() {
            *v = self.scale * (0..3).map(|k| self.rotation[i][k] * t[k]).sum::<f64>() + self.translation[i];
        }
        Similarity { scale: self.scale * first.scale, rotation, translation }
    }

    /// Column-major 4x4 (glTF's layout).
    pub fn to_matrix(&self) -> [f64; 16] {
        let mut m = [0.0; 16];
        for c in 0..3 {
            for r in 0..3 {
                m[c * 4 + r] = self.scale * self.rotation[r][c];
            }
        }
        m[12..15].copy_from_slice(&self.translation);
        m[15] = 1.0;
        m
    }

    /// Weighted least-squares fit of `target ≈ T(source)`; `with_scale=false` fits a rigid
    /// transform. `None` for fewer than 3 pairs or degenerate (collinear) input.
    pub fn fit(source: &[Vec3], target: &[Vec3], weights: Option<&[f64]>, with_scale: bool) -> Option<Similarity> {
        let n = source.len().min(target.len());
        if n < 3 {
            return None;
        }
        let w = |i: usize| weights.map_or(1.0, |w| w[i]);
        let total: f64 = (0..n).map(w).sum();
        if total <= 0.0 {
            return None;
        }
        let mut cs = [0.0; 3];
        let mut ct = [0.0; 3];
        for i in 0..n {
            for k in 0..3 {
                cs[k] += w(i) * f64::from(source[i][k]) / total;
                ct[k] += w(i) * f64::from(target[i][k]) / total;
            }
        }
        let mut m = [[0.0f64; 3]; 3]; // sum w (s - cs)(t - ct)^T
        let mut source_var = 0.0;
        for i in 0..n {
            let s: [f64; 3] = std::array::from_fn(|k| f64::from(source[i][k]) - cs[k]);
            let t: [f64; 3] = std::array::from_fn(|k| f64::from(target[i][k]) - ct[k]);
            for a in 0..3 {
                for b in 0..3 {
                    m[a][b] += w(i) * s[a] * t[b];
                }
            }
            source_var += w(i) * (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]);
        }
        if source_var <= 1e-30 {
            return None;
        }
        // Horn (1987): the rotation is the unit quaternion maximising q^T N q.
        let (sxx, sxy, sxz, syx, syy, syz, szx, szy, szz) =
            (m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2]);
        let nmat = [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ];
        let (values, vectors) = jacobi_eigen4(nmat);
        let best = (0..4).max_by(|&a, &b| values[a].total_cmp(&values[b]))?;
        let q = [vectors[0][best], vectors[1][best], vectors[2][best], vectors[3][best]];
        let rotation = quaternion_to_matrix(q);
        let mut rotated_dot = 0.0; // sum w t . R s
        for i in 0..n {
            let s: [f64; 3] = std::array::from_fn(|k| f64::from(source[i][k]) - cs[k]);
            let t: [f64; 3] = std::array::from_fn(|k| f64::from(target[i][k]) - ct[k]);
            for a in 0..3 {
                rotated_dot += w(i) * t[a] * (0..3).map(|b| rotation[a][b] * s[b]).sum::<f64>();
            }
        }
        let scale = if with_scale { (rotated_dot / source_var).max(1e-12) } else { 1.0 };
        let translation = std::array::from_fn(|a| ct[a] - scale * (0..3).map(|b| rotation[a][b] * cs[b]).sum::<f64>());
        Some(Similarity { scale, rotation, translation })
    }

    /// Rotation angle in degrees (for reports and tests).
    pub fn rotation_angle_deg(&self) -> f64 {
        let trace = self.rotation[0][0] + self.rotation[1][1] + self.rotation[2][2];
        ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
    }
}

fn quaternion_to_matrix([w, x, y, z]: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (w * w + x * x + y * y + z * z).sqrt();
    let (w, x, y, z) = (w / n, x / n, y / n, z / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Eigen-decomposition of a symmetric 4x4 matrix by cyclic Jacobi rotations; returns
/// (eigenvalues, eigenvectors as columns).
fn jacobi_eigen4(mut a: [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..64 {
        let off: f64 = (0..4).flat_map(|p| ((p + 1)..4).map(move |q| (p, q))).map(|(p, q)| a[p][q] * a[p][q]).sum();
        if off < 1e-30 {
            break;
        }
        for p in 0..4 {
            for q in (p + 1)..4 {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..4 {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..4 {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ([a[0][0], a[1][1], a[2][2], a[3][3]], v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_known_similarity() {
        let truth = Similarity {
            scale: 1.3,
            rotation: quaternion_to_matrix([0.9, 0.2, -0.3, 0.25]),
            translation: [0.1, -0.4, 0.25],
        };
        let source: Vec<Vec3> = (0..50)
            .map(|i| {
                let f = i as f32;
                [(f * 0.37).sin(), (f * 0.71).cos(), (f * 0.13).sin() * 0.5]
            })
            .collect();
        let target: Vec<Vec3> = source.iter().map(|p| truth.apply(*p)).collect();
        let fit = Similarity::fit(&source, &target, None, true).unwrap();
        assert!((fit.scale - 1.3).abs() < 1e-5);
        for i in 0..3 {
            assert!((fit.translation[i] - truth.translation[i]).abs() < 1e-5);
            for j in 0..3 {
                assert!((fit.rotation[i][j] - truth.rotation[i][j]).abs() < 1e-5);
            }
        }
        let rigid = Similarity::fit(
            &source,
            &source.iter().map(|p| Similarity { scale: 1.0, ..truth }.apply(*p)).collect::<Vec<_>>(),
            None,
            false,
        )
        .unwrap();
        assert!(
            (rigid.scale - 1.0).abs() < 1e-12
                && (rigid.rotation_angle_deg() - Similarity { scale: 1.0, ..truth }.rotation_angle_deg()).abs() < 1e-4
        );
        let composed = truth.after(&Similarity::IDENTITY);
        assert_eq!(composed.apply([0.3, 0.2, 0.1]), truth.apply([0.3, 0.2, 0.1]));
    }
}
