//! Mesh validation, normals, labels, texture sampling.

use super::*;

fn quad() -> Mesh {
    Mesh {
        positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        ..Mesh::default()
    }
}

#[test]
fn topology_is_the_set_of_wound_triangles_in_any_order() {
    let q = quad();
    let mut shuffled = q.clone();
    // Faces in another order, each from another corner: the same blendshape.
    shuffled.triangles = vec![[2, 3, 0], [1, 2, 0]];
    assert!(q.shares_topology_with(&shuffled));
    let mut flipped = q.clone();
    flipped.triangles[1] = [0, 3, 2];
    assert!(!q.shares_topology_with(&flipped), "a flipped winding is another surface");
    let mut other = q.clone();
    other.triangles[1] = [1, 2, 3];
    assert!(!q.shares_topology_with(&other));
    let mut more = q.clone();
    more.positions.push([0.0; 3]);
    assert!(!q.shares_topology_with(&more));
}

#[test]
fn vertex_labels_come_from_the_faces_around_each_vertex() {
    let mut m = quad();
    assert_eq!(m.labels_per_vertex(), None);
    m.face_labels = Some(vec![2, 1]);
    // Vertices 0 and 2 touch both faces (a tie: the smaller label), 1 only face 0, 3 only face 1.
    assert_eq!(m.labels_per_vertex(), Some(vec![1, 2, 1, 1]));
    m.vertex_labels = Some(vec![0, 0, 2, 2]);
    assert_eq!(m.labels_per_vertex(), Some(vec![0, 0, 2, 2]), "a mesh's own vertex labels win");
}

#[test]
fn validation_names_the_problem() {
    let p = Path::new("x.obj");
    assert!(matches!(Mesh::default().validated(p), Err(MeshError::Empty { .. })));
    let mut m = quad();
    m.positions[2][1] = f32::NAN;
    assert!(matches!(m.validated(p), Err(MeshError::NonFinite { .. })));
    let mut m = quad();
    m.triangles.push([0, 1, 9]);
    let err = m.validated(p).unwrap_err().to_string();
    assert!(err.contains("x.obj") && err.contains("vertex 9"), "{err}");
    let mut m = quad();
    m.triangles = vec![[0, 0, 1], [0, 1, 1]];
    assert!(matches!(m.validated(p), Err(MeshError::ZeroArea { .. })));
    let mut m = quad();
    m.triangles.push([0, 0, 2]);
    m.face_labels = Some(vec![1, 2, 3]);
    let (m, report) = m.validated(p).unwrap();
    assert_eq!(report.degenerate_dropped, 1);
    assert_eq!(m.triangles.len(), 2);
    assert_eq!(m.face_labels, Some(vec![1, 2]));
    assert!(m.normals.iter().all(|n| (n[2] - 1.0).abs() < 1e-6));
}

#[test]
fn bilinear_texture_sampling() {
    // 2x1 texture: black | white. The centre of texel 0 is u = 0.25.
    let t = Texture { width: 2, height: 1, rgba: vec![0, 0, 0, 255, 255, 255, 255, 255] };
    assert_eq!(t.sample([0.25, 0.5]), [0.0; 3]);
    assert_eq!(t.sample([0.75, 0.5]), [1.0; 3]);
    let mid = t.sample([0.5, 0.5]);
    assert!((mid[0] - 0.5).abs() < 1e-6);
}
