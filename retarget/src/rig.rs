//! The human face rig of g_ψ's geometric consistency loss: ICT-FaceKit's face with ARKit's
//! 51 shapes (`assets/ict-arkit-face.glb`, MIT), read with the project's glTF reader.
//!
//! The loss compares the rig driven by the tracked coefficients `w` with the rig driven by
//! the vocabulary's exemplars weighted by the predicted vocabulary weights `α`:
//! `H(e_neutral) + Σ_t α_t (H(e_t) − H(e_neutral))`. The rig is linear in its coefficients,
//! `H(c) = h_0 + D c`, so the mean squared vertex distance is `rᵀ G r` with
//! `r = w − e_neutral − Σ_t α_t (e_t − e_neutral)` and `G = DᵀD / V` (51 × 51): the exact
//! per-vertex loss, at the cost of a 51-vector (a test checks it against the vertices).

use crate::arkit::{self, Coefficients, RIG_COEFFICIENTS};
use crate::mapping::Mapping;
use rhpipe_geometry::{Mesh, MeshError, Vec3};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error(transparent)]
    Mesh(#[from] MeshError),
    #[error("{}: {message}", path.display())]
    Targets { path: PathBuf, message: String },
}

/// The bundled rig (copied from ICT-FaceKit with its licence beside it).
pub fn bundled_rig_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/ict-arkit-face.glb")
}

pub struct HumanRig {
    pub base: Mesh,
    /// Per ARKit coefficient (the first [`RIG_COEFFICIENTS`] of [`arkit::NAMES`]) its deltas.
    pub deltas: Vec<Vec<Vec3>>,
}

impl HumanRig {
    /// Reads an ARKit-named rig: every one of the 51 shared names must be a morph target
    /// (`tongueOut` may be too; other targets are ignored).
    pub fn load(path: &Path) -> Result<HumanRig, RigError> {
        let rig = rhpipe_geometry::gltf_io::read_morph_rig(path)?;
        let mut deltas: Vec<Option<Vec<Vec3>>> = vec![None; RIG_COEFFICIENTS];
        for (name, d) in rig.targets {
            if let Some(i) = arkit::index(&name).filter(|&i| i < RIG_COEFFICIENTS) {
                deltas[i] = Some(d);
            }
        }
        let missing: Vec<&str> =
            (0..RIG_COEFFICIENTS).filter(|&i| deltas[i].is_none()).map(|i| arkit::NAMES[i]).collect();
        if !missing.is_empty() {
            let message = format!("not an ARKit rig: no morph target for {}", missing.join(", "));
            return Err(RigError::Targets { path: path.to_path_buf(), message });
        }
        Ok(HumanRig { base: rig.base, deltas: deltas.into_iter().flatten().collect() })
    }

    /// The rig's vertices at coefficients `c`.
    pub fn drive(&self, c: &Coefficients) -> Vec<Vec3> {
        let mut positions = self.base.positions.clone();
        for (delta, &w) in self.deltas.iter().zip(c.iter()) {
            if w != 0.0 {
                for (p, d) in positions.iter_mut().zip(delta) {
                    (0..3).for_each(|k| p[k] += w * d[k]);
                }
            }
        }
        positions
    }

    /// `G = DᵀD / V`, row-major 51 × 51, in f64.
    pub fn gram(&self) -> Gram {
        let v = self.base.positions.len() as f64;
        let n = RIG_COEFFICIENTS;
        let mut g = vec![0.0f64; n * n];
        for i in 0..n {
            for j in i..n {
                let dot: f64 = self.deltas[i]
                    .iter()
                    .zip(&self.deltas[j])
                    .map(|(a, b)| (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) as f64)
                    .sum();
                g[i * n + j] = dot / v;
                g[j * n + i] = dot / v;
            }
        }
        Gram(g)
    }
}

/// The rig's Gram matrix: the geometric consistency loss without the vertices.
#[derive(Clone)]
pub struct Gram(pub Vec<f64>);

impl Gram {
    /// The residual coefficients `r` of tracked `w` against vocabulary weights `alpha`.
    pub fn residual(mapping: &Mapping, w: &Coefficients, alpha: &[f32]) -> [f64; RIG_COEFFICIENTS] {
        std::array::from_fn(|i| {
            let n = mapping.neutral_exemplar[i] as f64;
            let voc: f64 = mapping.target_exemplars.iter().zip(alpha).map(|(e, &a)| a as f64 * (e[i] as f64 - n)).sum();
            w[i] as f64 - n - voc
        })
    }

    /// The mean squared distance (rig units squared: cm² for ICT) between the rig at `w` and
    /// the rig at the exemplars weighted by `alpha`.
    pub fn consistency(&self, mapping: &Mapping, w: &Coefficients, alpha: &[f32]) -> f64 {
        let r = Gram::residual(mapping, w, alpha);
        let n = RIG_COEFFICIENTS;
        (0..n).map(|i| r[i] * (0..n).map(|j| self.0[i * n + j] * r[j]).sum::<f64>()).sum()
    }
}
