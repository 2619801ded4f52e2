//! The mesh type every stage after import works with, and its validation.

use crate::Vec3;
use std::path::{Path, PathBuf};

/// An RGBA8 texture, rows top to bottom (glTF's convention: uv (0,0) is the top-left).
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
}

impl Texture {
    /// Bilinear sample at glTF uv (u right, v down), repeat wrapping, values in [0, 1].
    pub fn sample(&self, uv: [f32; 2]) -> [f32; 3] {
        let (w, h) = (self.width as i64, self.height as i64);
        if w == 0 || h == 0 {
            return [1.0; 3];
        }
        let x = uv[0] * self.width as f32 - 0.5;
        let y = uv[1] * self.height as f32 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let texel = |xi: i64, yi: i64| -> [f32; 3] {
            let (xi, yi) = (xi.rem_euclid(w), yi.rem_euclid(h));
            let i = ((yi * w + xi) * 4) as usize;
            [self.rgba[i] as f32 / 255.0, self.rgba[i + 1] as f32 / 255.0, self.rgba[i + 2] as f32 / 255.0]
        };
        let (x0, y0) = (x0 as i64, y0 as i64);
        let (a, b, c, d) = (texel(x0, y0), texel(x0 + 1, y0), texel(x0, y0 + 1), texel(x0 + 1, y0 + 1));
        let mut out = [0.0; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bottom = c[k] + (d[k] - c[k]) * fx;
            out[k] = top + (bottom - top) * fy;
        }
        out
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
    /// Area-weighted vertex normals, always computed here (files' normals are not trusted).
    pub normals: Vec<Vec3>,
    /// Per-vertex linear RGB in [0, 1].
    pub colors: Option<Vec<Vec3>>,
    /// Per-vertex uv in glTF's convention (v down).
    pub uvs: Option<Vec<[f32; 2]>>,
    pub texture: Option<Texture>,
    /// Semantic label per vertex (0 = other; the vocabulary's regions > 0).
    pub vertex_labels: Option<Vec<u8>>,
    /// Semantic label per triangle.
    pub face_labels: Option<Vec<u8>>,
}

/// What reading a mesh found that was fixed or is worth knowing (not fatal).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MeshReport {
    /// Zero-area or repeated-vertex triangles that were dropped.
    pub degenerate_dropped: usize,
    pub warnings: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error("{path}: unsupported mesh format (expected .obj, .gltf or .glb)")]
    UnsupportedFormat { path: PathBuf },
    #[error("{path}: cannot read: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path}: cannot write: {message}")]
    Write { path: PathBuf, message: String },
    #[error("{path}: the mesh is empty ({vertices} vertices, {triangles} triangles)")]
    Empty { path: PathBuf, vertices: usize, triangles: usize },
    /// `location` as the file counts: an OBJ's line and `v` number, a glTF primitive's
    /// POSITION element.
    #[error("{path}: {location} has a non-finite position {position:?}")]
    NonFinite { path: PathBuf, location: String, position: Vec3 },
    #[error("{path}: triangle {triangle} refers to vertex {index}, but there are {vertices}")]
    IndexOutOfRange { path: PathBuf, triangle: usize, index: u32, vertices: usize },
    #[error("{path}: every triangle has zero area")]
    ZeroArea { path: PathBuf },
    #[error("{path}: texture {texture} is missing")]
    MissingTexture { path: PathBuf, texture: PathBuf },
    #[error("{path}: {attribute} has {got} entries for {expected} {of}")]
    AttributeLength { path: PathBuf, attribute: &'static str, got: usize, expected: usize, of: &'static str },
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
pub fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn norm(a: Vec3) -> f32 {
    dot(a, a).sqrt()
}
pub fn normalize(a: Vec3) -> Vec3 {
    let n = norm(a);
    if n > 0.0 {
        [a[0] / n, a[1] / n, a[2] / n]
    } else {
        [0.0; 3]
    }
}

/// Area-weighted unit vertex normals of `positions` under `triangles` into `normals`
/// (resized; reused across frames by a live blend).
pub fn vertex_normals_into(positions: &[Vec3], triangles: &[[u32; 3]], normals: &mut Vec<Vec3>) {
    normals.clear();
    normals.resize(positions.len(), [0.0; 3]);
    for &[a, b, c] in triangles {
        let (pa, pb, pc) = (positions[a as usize], positions[b as usize], positions[c as usize]);
        let n = cross(sub(pb, pa), sub(pc, pa));
        for v in [a, b, c] {
            let acc = &mut normals[v as usize];
            for k in 0..3 {
                acc[k] += n[k];
            }
        }
    }
    normals.iter_mut().for_each(|n| *n = normalize(*n));
}

impl Mesh {
    /// Checks and cleans a freshly read mesh: every error names `path`; degenerate
    /// triangles are dropped and counted; normals are computed.
    pub fn validated(mut self, path: &Path) -> Result<(Mesh, MeshReport), MeshError> {
        let path_buf = path.to_path_buf();
        let vertices = self.positions.len();
        if vertices == 0 || self.triangles.is_empty() {
            return Err(MeshError::Empty { path: path_buf, vertices, triangles: self.triangles.len() });
        }
        if let Some((vertex, position)) =
            self.positions.iter().enumerate().find(|(_, p)| p.iter().any(|c| !c.is_finite()))
        {
            return Err(MeshError::NonFinite {
                path: path_buf,
                location: format!("vertex {vertex} (0-based)"),
                position: *position,
            });
        }
        for (triangle, tri) in self.triangles.iter().enumerate() {
            if let Some(&index) = tri.iter().find(|&&i| i as usize >= vertices) {
                return Err(MeshError::IndexOutOfRange { path: path_buf, triangle, index, vertices });
            }
        }
        let check = |attribute: &'static str, got: Option<usize>| match got {
            Some(got) if got != vertices => Err(MeshError::AttributeLength {
                path: path.to_path_buf(),
                attribute,
                got,
                expected: vertices,
                of: "vertices",
            }),
            _ => Ok(()),
        };
        check("colors", self.colors.as_ref().map(Vec::len))?;
        check("uvs", self.uvs.as_ref().map(Vec::len))?;
        check("vertex labels", self.vertex_labels.as_ref().map(Vec::len))?;
        if let Some(labels) = &self.face_labels {
            if labels.len() != self.triangles.len() {
                return Err(MeshError::AttributeLength {
                    path: path_buf,
                    attribute: "face labels",
                    got: labels.len(),
                    expected: self.triangles.len(),
                    of: "triangles",
                });
            }
        }
        let keep: Vec<bool> = self.triangles.iter().map(|t| self.triangle_area(*t) > 0.0).collect();
        let dropped = keep.iter().filter(|k| !**k).count();
        if dropped == self.triangles.len() {
            return Err(MeshError::ZeroArea { path: path_buf });
        }
        if dropped > 0 {
            let mut i = 0;
            self.triangles.retain(|_| {
                i += 1;
                keep[i - 1]
            });
            if let Some(labels) = &mut self.face_labels {
                let mut i = 0;
                labels.retain(|_| {
                    i += 1;
                    keep[i - 1]
                });
            }
        }
        let mut report = MeshReport { degenerate_dropped: dropped, warnings: Vec::new() };
        if dropped > 0 {
            report.warnings.push(format!("{}: dropped {dropped} degenerate triangle(s)", path.display()));
        }
        self.compute_normals();
        Ok((self, report))
    }

    pub fn triangle_area(&self, [a, b, c]: [u32; 3]) -> f32 {
        let (pa, pb, pc) = (self.positions[a as usize], self.positions[b as usize], self.positions[c as usize]);
        0.5 * norm(cross(sub(pb, pa), sub(pc, pa)))
    }

    /// Area-weighted vertex normals (the un-normalized face normal is twice the area).
    /// Per-vertex labels: the mesh's own, or from its face labels (OBJ carries those): each
    /// vertex takes the most common label of its faces (ties: the smaller label).
    pub fn labels_per_vertex(&self) -> Option<Vec<u8>> {
        if let Some(labels) = &self.vertex_labels {
            return Some(labels.clone());
        }
        let faces = self.face_labels.as_ref()?;
        let kinds = usize::from(faces.iter().copied().max().unwrap_or(0)) + 1;
        let mut counts = vec![0u32; self.positions.len() * kinds];
        for (t, label) in self.triangles.iter().zip(faces) {
            for v in t {
                counts[*v as usize * kinds + usize::from(*label)] += 1;
            }
        }
        Some(
            counts
                .chunks_exact(kinds)
                .map(|c| (0..kinds).max_by_key(|l| (c[*l], std::cmp::Reverse(*l))).map_or(0, |l| l as u8))
                .collect(),
        )
    }

    pub fn compute_normals(&mut self) {
        let mut normals = Vec::new();
        vertex_normals_into(&self.positions, &self.triangles, &mut normals);
        self.normals = normals;
    }

    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in &self.positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        (lo, hi)
    }

    /// The same mesh (topology, attributes) on new vertex positions, normals recomputed.
    pub fn with_positions(&self, positions: Vec<Vec3>) -> Mesh {
        let mut out = self.clone();
        out.positions = positions;
        out.compute_normals();
        out
    }

    /// The mesh moved by a similarity, normals recomputed; the identity leaves it as it is.
    pub fn transformed(&self, t: &crate::Similarity) -> Mesh {
        if *t == crate::Similarity::IDENTITY {
            return self.clone();
        }
        self.with_positions(self.positions.iter().map(|p| t.apply(*p)).collect())
    }

    /// Whether `other` is a blendshape of this mesh: as many vertices, and the same
    /// triangles, each with its winding (a rotation of its corners), in any order —
    /// exporters regroup faces by material, which moves no vertex.
    pub fn shares_topology_with(&self, other: &Mesh) -> bool {
        if self.positions.len() != other.positions.len() || self.triangles.len() != other.triangles.len() {
            return false;
        }
        if self.triangles == other.triangles {
            return true;
        }
        // Each triangle from its smallest corner (the winding kept), then sorted.
        let canonical = |triangles: &[[u32; 3]]| {
            let mut out: Vec<[u32; 3]> = triangles
                .iter()
                .map(|&[a, b, c]| match (a <= b && a <= c, b <= c) {
                    (true, _) => [a, b, c],
                    (false, true) => [b, c, a],
                    (false, false) => [c, a, b],
                })
                .collect();
            out.sort_unstable();
            out
        };
        canonical(&self.triangles) == canonical(&other.triangles)
    }

    pub fn surface_area(&self) -> f64 {
        self.triangles.iter().map(|t| f64::from(self.triangle_area(*t))).sum()
    }

    /// Appends another mesh (attributes present in only one side are filled with defaults:
    /// white colour, uv 0, label 0). Used to merge the objects of an OBJ or the primitives
    /// of a glTF scene into one mesh.
    pub fn append(&mut self, other: Mesh) {
        let offset = self.positions.len() as u32;
        let (n_self, n_other) = (self.positions.len(), other.positions.len());
        let (t_self, t_other) = (self.triangles.len(), other.triangles.len());
        fn merge<T: Clone>(a: &mut Option<Vec<T>>, b: Option<Vec<T>>, n_a: usize, n_b: usize, fill: T) {
            match (a.as_mut(), b) {
                (None, None) => {}
                (Some(a), Some(b)) => a.extend(b),
                (Some(a), None) => a.extend(std::iter::repeat_n(fill, n_b)),
                (None, Some(b)) => {
                    let mut v = vec![fill; n_a];
                    v.extend(b);
                    *a = Some(v);
                }
            }
        }
        merge(&mut self.colors, other.colors, n_self, n_other, [1.0; 3]);
        merge(&mut self.uvs, other.uvs, n_self, n_other, [0.0; 2]);
        merge(&mut self.vertex_labels, other.vertex_labels, n_self, n_other, 0);
        merge(&mut self.face_labels, other.face_labels, t_self, t_other, 0);
        self.positions.extend(other.positions);
        self.normals.extend(other.normals);
        self.triangles.extend(other.triangles.into_iter().map(|t| t.map(|i| i + offset)));
        if self.texture.is_none() {
            self.texture = other.texture;
        }
    }
}

#[cfg(test)]
mod tests;

/// Topology facts the import stage reports (reconstructions are often non-manifold, with
/// holes and floating parts).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Topology {
    /// Edges shared by more than two triangles.
    pub non_manifold_edges: usize,
    /// Edges of exactly one triangle.
    pub boundary_edges: usize,
    /// Closed loops of boundary edges (holes, counting an open mesh's rim as one).
    pub holes: usize,
    /// Connected parts (triangles sharing a vertex are connected).
    pub components: usize,
}

struct UnionFind(Vec<u32>);

impl UnionFind {
    fn new(n: usize) -> Self {
        UnionFind((0..n as u32).collect())
    }
    fn find(&mut self, mut x: u32) -> u32 {
        while self.0[x as usize] != x {
            self.0[x as usize] = self.0[self.0[x as usize] as usize];
            x = self.0[x as usize];
        }
        x
    }
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.0[ra.max(rb) as usize] = ra.min(rb);
        }
    }
}

impl Mesh {
    pub fn topology(&self) -> Topology {
        let mut edges: Vec<(u32, u32)> = self
            .triangles
            .iter()
            .flat_map(|&[a, b, c]| [(a, b), (b, c), (c, a)])
            .map(|(x, y)| (x.min(y), x.max(y)))
            .collect();
        edges.sort_unstable();
        let mut topology = Topology::default();
        let mut boundary_vertices = UnionFind::new(self.positions.len());
        let mut on_boundary = vec![false; self.positions.len()];
        let mut i = 0;
        while i < edges.len() {
            let mut j = i;
            while j < edges.len() && edges[j] == edges[i] {
                j += 1;
            }
            match j - i {
                1 => {
                    topology.boundary_edges += 1;
                    let (a, b) = edges[i];
                    boundary_vertices.union(a, b);
                    on_boundary[a as usize] = true;
                    on_boundary[b as usize] = true;
                }
                2 => {}
                _ => topology.non_manifold_edges += 1,
            }
            i = j;
        }
        topology.holes = (0..self.positions.len() as u32)
            .filter(|&v| on_boundary[v as usize] && boundary_vertices.find(v) == v)
            .count();
        let mut parts = UnionFind::new(self.positions.len());
        for &[a, b, c] in &self.triangles {
            parts.union(a, b);
            parts.union(b, c);
        }
        let mut used = vec![false; self.positions.len()];
        self.triangles.iter().flatten().for_each(|&v| used[v as usize] = true);
        topology.components =
            (0..self.positions.len() as u32).filter(|&v| used[v as usize] && parts.find(v) == v).count();
        topology
    }
}

#[cfg(test)]
mod topology_tests {
    #[test]
    fn sphere_is_closed_quad_has_one_hole_two_parts_count() {
        let sphere = crate::shapes::icosphere([0.0; 3], 1.0, 2);
        assert_eq!(
            sphere.topology(),
            super::Topology { non_manifold_edges: 0, boundary_edges: 0, holes: 0, components: 1 }
        );
        let mut two = crate::shapes::quad(0.0, 1.0, 0.0, 1.0, 0.0);
        two.append(crate::shapes::quad(2.0, 3.0, 0.0, 1.0, 0.0));
        let t = two.topology();
        assert_eq!((t.boundary_edges, t.holes, t.components), (8, 2, 2));
    }
}
