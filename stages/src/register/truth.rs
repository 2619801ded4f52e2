//! `register`'s ground-truth score: the mean per-vertex distance of a corresponded
//! prediction to the registered blendshape it should have reached.
//!
//! The truth of an identity is `<register.ground_truth>/<identity>/`: one `<expression>.glb`
//! per expression (one topology, in the neutral input's frame), and `provenance.json`,
//! which says what the truth was made for:
//!
//! ```json
//! {"vertices": 35012, "reconstructions": {"open_m_open_e": "<sha256>", "frown": "<sha256>", ...}}
//! ```
//!
//! `vertices` is the vertex count of every truth mesh; `reconstructions` holds, per
//! expression, the SHA-256 of the reconstruction file it belongs to (what `import`'s
//! `sha256` column records). A truth scored against other meshes is a silent wrong number
//! (a third-party scan in place of a fixture head scored 0.49 head sizes and moved the
//! summary's mean from ~0.013 to 0.34), so it must prove it belongs: without a readable
//! provenance, or when the imported neutral is not the one it names, or a truth mesh has
//! another vertex count or other triangles than the truth's neutral, the identity has no
//! ground-truth score; when only an expression's reconstruction differs, that expression
//! has none. Each case is a warning naming the identity (and expression); the registration
//! itself goes on. The fixture writes the provenance with its truth.

use rayon::prelude::*;
use rhpipe_geometry::mesh::{dot, norm, sub};
use rhpipe_geometry::{Mesh, Vec3};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The file in each identity's truth folder that names the reconstructions it was made for.
pub const PROVENANCE_FILE: &str = "provenance.json";

/// `provenance.json` (see the module docs).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Provenance {
    vertices: usize,
    reconstructions: BTreeMap<String, String>,
}

/// Where a neutral vertex lies on the truth's neutral: (triangle, barycentric weights).
pub(super) type Location = Option<(u32, [f32; 3])>;

/// An identity's ground truth: its neutral (with a scene for closest points) and the
/// expressions proven to belong to the imported reconstructions.
pub(super) struct Truth {
    scene: rhpipe_render::Scene,
    neutral: Mesh,
    expressions: BTreeMap<String, Mesh>,
}

/// Why an identity's (or an expression's) truth is not used.
#[derive(Debug, thiserror::Error)]
pub(super) enum TruthError {
    #[error("{}: {source} (the truth must name the reconstructions it was made for)", path.display())]
    NoProvenance { path: PathBuf, source: std::io::Error },
    #[error("{}: {source}", path.display())]
    BadProvenance { path: PathBuf, source: serde_json::Error },
    #[error("the truth was made for another `{expression}` reconstruction (sha256 {made_for}…, imported {imported}…)")]
    MadeForAnother { expression: String, made_for: String, imported: String },
    #[error("{} names no `{expression}` reconstruction", path.display())]
    NotNamed { path: PathBuf, expression: String },
    #[error("no imported `{0}` reconstruction to compare with")]
    NoReconstruction(String),
    #[error(transparent)]
    Read(#[from] rhpipe_geometry::MeshError),
    #[error("{}: {vertices} vertices, the provenance says {said}", path.display())]
    VertexCount { path: PathBuf, vertices: usize, said: usize },
    #[error("{}: other triangles than the truth's `{neutral}`", path.display())]
    OtherTriangles { path: PathBuf, neutral: String },
    #[error(transparent)]
    Embree(#[from] rhpipe_render::EmbreeError),
}

impl Truth {
    /// Reads and checks an identity's truth; `Err` says why the identity has no score.
    /// `reconstructions`: per expression, the imported file's SHA-256.
    pub(super) fn load(
        device: &rhpipe_render::Device,
        folder: &Path,
        identity: &str,
        expressions: &[String],
        neutral_name: &str,
        transform: &[f64; 16],
        reconstructions: &BTreeMap<String, String>,
    ) -> Result<Truth, TruthError> {
        let provenance_path = folder.join(PROVENANCE_FILE);
        let provenance: Provenance = std::fs::read(&provenance_path)
            .map_err(|source| TruthError::NoProvenance { path: provenance_path.clone(), source })
            .and_then(|bytes| {
                serde_json::from_slice(&bytes)
                    .map_err(|source| TruthError::BadProvenance { path: provenance_path.clone(), source })
            })?;
        let belongs = |e: &str| -> Result<(), TruthError> {
            match (provenance.reconstructions.get(e), reconstructions.get(e)) {
                (Some(made_for), Some(imported)) if made_for == imported => Ok(()),
                (Some(made_for), Some(imported)) => Err(TruthError::MadeForAnother {
                    expression: e.to_string(),
                    made_for: short(made_for).to_string(),
                    imported: short(imported).to_string(),
                }),
                (None, _) => Err(TruthError::NotNamed { path: provenance_path.clone(), expression: e.to_string() }),
                (_, None) => Err(TruthError::NoReconstruction(e.to_string())),
            }
        };
        let read = |e: &str| -> Result<Mesh, TruthError> {
            let path = folder.join(format!("{e}.glb"));
            let (mut mesh, _) = rhpipe_geometry::read_mesh(&path)?;
            if mesh.positions.len() != provenance.vertices {
                return Err(TruthError::VertexCount {
                    path,
                    vertices: mesh.positions.len(),
                    said: provenance.vertices,
                });
            }
            mesh.positions = mesh.positions.iter().map(|p| apply_matrix(transform, *p)).collect();
            Ok(mesh)
        };
        belongs(neutral_name)?;
        let neutral = read(neutral_name)?;
        let mut meshes = BTreeMap::new();
        for e in expressions {
            let mesh = belongs(e).and_then(|()| read(e)).and_then(|m| match m.triangles == neutral.triangles {
                true => Ok(m),
                false => Err(TruthError::OtherTriangles {
                    path: folder.join(format!("{e}.glb")),
                    neutral: neutral_name.to_string(),
                }),
            });
            match mesh {
                Ok(mesh) => _ = meshes.insert(e.clone(), mesh),
                Err(m) => tracing::warn!("identity {identity}, expression {e}: no ground-truth score: {m}"),
            }
        }
        let scene = device.scene(&neutral)?;
        Ok(Truth { scene, neutral, expressions: meshes })
    }

    /// Where each neutral vertex is on the truth's neutral.
    pub(super) fn locate(&self, vertices: &[Vec3]) -> Vec<Location> {
        vertices
            .par_iter()
            .map(|v| {
                let (p, t, _) = self.scene.closest_point(*v, f32::INFINITY)?;
                let [a, b, c] = self.neutral.triangles[t as usize].map(|i| self.neutral.positions[i as usize]);
                Some((t, barycentric(p, a, b, c)))
            })
            .collect()
    }

    /// Mean per-vertex error of `predicted` (neutral topology) against the truth of
    /// `expression`, overall and per label (1 eye, 2 mouth); `None` where there is no truth.
    pub(super) fn errors(
        &self,
        expression: &str,
        located: &[Location],
        predicted: &[Vec3],
        labels: Option<&[u8]>,
    ) -> [Option<f32>; 3] {
        let Some(truth) = self.expressions.get(expression) else { return [None; 3] };
        let mut sums = [(0.0f64, 0usize); 3];
        for (i, (loc, p)) in located.iter().zip(predicted).enumerate() {
            let Some((t, w)) = loc else { continue };
            let [a, b, c] = truth.triangles[*t as usize].map(|v| truth.positions[v as usize]);
            let g: Vec3 = std::array::from_fn(|k| w[0] * a[k] + w[1] * b[k] + w[2] * c[k]);
            let e = f64::from(norm(sub(*p, g)));
            sums[0].0 += e;
            sums[0].1 += 1;
            if let Some(label) = labels.map(|l| l[i]).filter(|l| (1..=2).contains(l)) {
                sums[label as usize].0 += e;
                sums[label as usize].1 += 1;
            }
        }
        let mean = |(s, n): (f64, usize)| (n > 0).then(|| (s / n as f64) as f32);
        [
            mean(sums[0]),
            if labels.is_some() { mean(sums[1]) } else { None },
            if labels.is_some() { mean(sums[2]) } else { None },
        ]
    }
}

fn short(digest: &str) -> &str {
    digest.get(..12).unwrap_or(digest)
}

fn apply_matrix(m: &[f64; 16], p: Vec3) -> Vec3 {
    let [x, y, z] = p.map(f64::from);
    std::array::from_fn(|r| (m[r] * x + m[4 + r] * y + m[8 + r] * z + m[12 + r]) as f32)
}

fn barycentric(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> [f32; 3] {
    let (v0, v1, v2) = (sub(b, a), sub(c, a), sub(p, a));
    let (d00, d01, d11, d20, d21) = (dot(v0, v0), dot(v0, v1), dot(v1, v1), dot(v2, v0), dot(v2, v1));
    let denom = d00 * d11 - d01 * d01;
    if denom.abs() < 1e-20 {
        return [1.0, 0.0, 0.0];
    }
    let v = (d11 * d20 - d01 * d21) / denom;
    let w = (d00 * d21 - d01 * d20) / denom;
    [1.0 - v - w, v, w]
}
