//! OBJ and glTF/GLB round trips, node transforms, and the errors and warnings of bad files.

use rhpipe_geometry::gltf_io::{read_gltf, write_glb};
use rhpipe_geometry::obj::{read_obj, write_obj};
use rhpipe_geometry::shapes::{icosphere, quad};
use rhpipe_geometry::{read_mesh, MeshError, Texture};

fn textured_quad() -> rhpipe_geometry::Mesh {
    let mut mesh = quad(-0.5, 0.5, -0.5, 0.5, 0.1);
    mesh.texture = Some(Texture { width: 2, height: 2, rgba: vec![255, 0, 0, 255, 0, 255, 0, 255, 0, 0, 255, 255, 255, 255, 255, 255] });
    mesh
}

#[test]
fn obj_round_trip_keeps_geometry_uvs_texture_and_colours() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = textured_quad();
    let path = dir.path().join("quad.obj");
    write_obj(&mesh, &path).unwrap();
    let (back, report) = read_obj(&path).unwrap();
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    assert_eq!(back.triangles.len(), 2);
    assert_eq!(back.texture, mesh.texture);
    // tobj's single-index mode may reorder vertices: compare (position, uv) pairs as sets.
    let mut a: Vec<String> = mesh.positions.iter().zip(mesh.uvs.as_ref().unwrap()).map(|(p, uv)| format!("{p:?}{uv:?}")).collect();
    let mut b: Vec<String> = back.positions.iter().zip(back.uvs.as_ref().unwrap()).map(|(p, uv)| format!("{p:?}{uv:?}")).collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);

    let mut coloured = icosphere([0.0; 3], 0.5, 1);
    coloured.colors = Some(coloured.positions.iter().map(|p| [p[0] + 0.5, p[1] + 0.5, 0.25]).collect());
    let path = dir.path().join("ball.obj");
    write_obj(&coloured, &path).unwrap();
    let (back, _) = read_mesh(&path).unwrap();
    assert_eq!(back.positions.len(), coloured.positions.len());
    let pairs = |m: &rhpipe_geometry::Mesh| {
        let mut v: Vec<String> = m.positions.iter().zip(m.colors.as_ref().unwrap()).map(|(p, c)| format!("{p:?}{c:?}")).collect();
        v.sort();
        v
    };
    assert_eq!(pairs(&back), pairs(&coloured));
    assert!((back.surface_area() - coloured.surface_area()).abs() < 1e-5);
}

#[test]
fn glb_round_trip_keeps_everything_including_labels() {
    let dir = tempfile::tempdir().unwrap();
    let mut mesh = textured_quad();
    mesh.colors = Some(vec![[0.1, 0.2, 0.3]; 4]);
    mesh.vertex_labels = Some(vec![0, 1, 2, 1]);
    let path = dir.path().join("quad.glb");
    write_glb(&mesh, &path).unwrap();
    let (back, report) = read_gltf(&path).unwrap();
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    assert_eq!(back.positions, mesh.positions);
    assert_eq!(back.triangles, mesh.triangles);
    assert_eq!(back.uvs, mesh.uvs);
    assert_eq!(back.colors, mesh.colors);
    assert_eq!(back.vertex_labels, mesh.vertex_labels);
    assert_eq!(back.texture, mesh.texture);
    assert_eq!(back.normals, mesh.normals);
}

#[test]
fn gltf_node_transforms_are_applied_and_external_buffers_read() {
    let dir = tempfile::tempdir().unwrap();
    // A .gltf with an external .bin: one triangle, under a parent node translated by (1,2,3)
    // and a child scaled by 2.
    let positions: [f32; 9] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let bytes: Vec<u8> = positions.iter().flat_map(|f| f.to_le_bytes()).collect();
    std::fs::write(dir.path().join("tri.bin"), &bytes).unwrap();
    let gltf = serde_json::json!({
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"translation": [1.0, 2.0, 3.0], "children": [1]}, {"scale": [2.0, 2.0, 2.0], "mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "buffers": [{"uri": "tri.bin", "byteLength": 36}],
        "bufferViews": [{"buffer": 0, "byteLength": 36}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]}]
    });
    let path = dir.path().join("tri.gltf");
    std::fs::write(&path, serde_json::to_vec(&gltf).unwrap()).unwrap();
    let (mesh, _) = read_gltf(&path).unwrap();
    assert_eq!(mesh.positions, vec![[1.0, 2.0, 3.0], [3.0, 2.0, 3.0], [1.0, 4.0, 3.0]]);
    std::fs::remove_file(dir.path().join("tri.bin")).unwrap();
    let err = read_gltf(&path).unwrap_err().to_string();
    assert!(err.contains("tri.gltf"), "{err}");
}

#[test]
fn bad_files_give_specific_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let empty = write("empty.obj", "# nothing\n");
    assert!(matches!(read_obj(&empty), Err(MeshError::Empty { .. })));
    let nan = write("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n");
    let err = read_obj(&nan).unwrap_err();
    assert!(matches!(err, MeshError::NonFinite { vertex: 2, .. } | MeshError::Read { .. }), "{err}");
    assert!(err.to_string().contains("nan.obj"));
    let flat = write("flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n");
    assert!(matches!(read_obj(&flat), Err(MeshError::ZeroArea { .. })));
    let degenerate = write("degenerate.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nf 1 2 3\nf 1 2 4\n");
    let (mesh, report) = read_obj(&degenerate).unwrap();
    assert_eq!((mesh.triangles.len(), report.degenerate_dropped), (1, 1));
    let out_of_range = write("range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n");
    let err = read_obj(&out_of_range).unwrap_err().to_string();
    assert!(err.contains("range.obj"), "{err}");
    write("missing.mtl", "newmtl m\nmap_Kd nowhere.png\n");
    let missing_texture = write("missing.obj", "mtllib missing.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3\n");
    let (mesh, report) = read_obj(&missing_texture).unwrap();
    assert!(mesh.texture.is_none());
    assert!(report.warnings.iter().any(|w| w.contains("nowhere.png") && w.contains("missing")), "{:?}", report.warnings);
    let garbage = write("garbage.glb", "not a glb");
    assert!(read_mesh(&garbage).unwrap_err().to_string().contains("garbage.glb"));
    assert!(matches!(read_mesh(&write("mesh.ply", "")), Err(MeshError::UnsupportedFormat { .. })));
}
