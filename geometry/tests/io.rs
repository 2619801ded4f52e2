//! OBJ and glTF/GLB round trips, node transforms, and the errors and warnings of bad files.

use rhpipe_geometry::gltf_io::{read_gltf, write_glb};
use rhpipe_geometry::obj::{read_obj, write_obj};
use rhpipe_geometry::shapes::{icosphere, quad};
use rhpipe_geometry::{read_mesh, MeshError, Texture};

fn textured_quad() -> rhpipe_geometry::Mesh {
    let mut mesh = quad(-0.5, 0.5, -0.5, 0.5, 0.1);
    mesh.texture = Some(Texture {
        width: 2,
        height: 2,
        rgba: vec![255, 0, 0, 255, 0, 255, 0, 255, 0, 0, 255, 255, 255, 255, 255, 255],
    });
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
    // The file's vertex order is kept: vertex k is the k-th `v` line.
    assert_eq!((&back.positions, &back.uvs, &back.triangles), (&mesh.positions, &mesh.uvs, &mesh.triangles));

    let mut coloured = icosphere([0.0; 3], 0.5, 1);
    coloured.colors = Some(coloured.positions.iter().map(|p| [p[0] + 0.5, p[1] + 0.5, 0.25]).collect());
    let path = dir.path().join("ball.obj");
    write_obj(&coloured, &path).unwrap();
    let (back, _) = read_mesh(&path).unwrap();
    assert_eq!(back.positions.len(), coloured.positions.len());
    assert_eq!(
        (&back.positions, &back.colors, &back.triangles),
        (&coloured.positions, &coloured.colors, &coloured.triangles)
    );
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
    // Located as the file counts: the line, and the `v` number faces would use.
    assert!(matches!(err, MeshError::NonFinite { .. }), "{err}");
    assert!(err.to_string().contains("nan.obj: line 3 (`v` 3)"), "{err}");
    let flat = write("flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n");
    assert!(matches!(read_obj(&flat), Err(MeshError::ZeroArea { .. })));
    let degenerate = write("degenerate.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nf 1 2 3\nf 1 2 4\n");
    let (mesh, report) = read_obj(&degenerate).unwrap();
    assert_eq!((mesh.triangles.len(), report.degenerate_dropped), (1, 1));
    let out_of_range = write("range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n");
    let err = read_obj(&out_of_range).unwrap_err().to_string();
    assert!(err.contains("range.obj"), "{err}");
    write("missing.mtl", "newmtl m\nmap_Kd nowhere.png\n");
    let missing_texture = write(
        "missing.obj",
        "mtllib missing.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3\n",
    );
    let (mesh, report) = read_obj(&missing_texture).unwrap();
    assert!(mesh.texture.is_none());
    assert!(
        report.warnings.iter().any(|w| w.contains("nowhere.png") && w.contains("missing")),
        "{:?}",
        report.warnings
    );
    let garbage = write("garbage.glb", "not a glb");
    assert!(read_mesh(&garbage).unwrap_err().to_string().contains("garbage.glb"));
    assert!(matches!(read_mesh(&write("mesh.ply", "")), Err(MeshError::UnsupportedFormat { .. })));
}

/// Faces that use vertices out of order (as a corresponded prediction's do: the neutral's
/// `v` order, its triangles), polygons, negative indices and `v//vn`: the vertex order and the
/// triangles are the file's.
#[test]
fn obj_faces_out_of_order_keep_the_files_vertex_order() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("order.obj");
    std::fs::write(&path, "# by hand\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 0.5 1\nvn 0 0 1\nf 5 3 2\nf -1 -2 -4\nf 4//1 1//1 2//1 3//1\n").unwrap();
    let (mesh, report) = read_obj(&path).unwrap();
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    assert_eq!(
        mesh.positions,
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.5, 1.0]]
    );
    assert_eq!(mesh.triangles, vec![[4, 2, 1], [4, 3, 1], [3, 0, 1], [3, 1, 2]]);
}

/// `vt` indices that differ from `v` indices: a vertex is split only where faces give it a
/// second `vt`, the copy appended after the file's vertices, with a warning.
#[test]
fn obj_vertices_split_only_where_uvs_force_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seam.obj");
    // Two triangles sharing the edge 2-3; vertex 3 has one uv in the first face, another in the second.
    std::fs::write(&path, "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\nf 1/1 2/2 3/3\nf 1/1 3/5 4/4\n").unwrap();
    let (mesh, report) = read_obj(&path).unwrap();
    assert_eq!(mesh.positions.len(), 5, "one copy");
    assert_eq!(&mesh.positions[..4], &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]);
    assert_eq!(mesh.positions[4], [1.0, 1.0, 0.0]);
    assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 4, 3]]);
    let uvs = mesh.uvs.unwrap();
    assert_eq!((uvs[2], uvs[4]), ([1.0, 0.0], [0.5, 0.5]), "v flipped to glTF's convention");
    assert!(report.warnings.iter().any(|w| w.contains("1 vertices split")), "{:?}", report.warnings);
}

#[test]
fn obj_face_index_out_of_bounds_names_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.obj");
    std::fs::write(&path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n").unwrap();
    let message = read_obj(&path).unwrap_err().to_string();
    assert!(
        message.contains("bad.obj") && message.contains("line 5") && message.contains("out of bounds"),
        "{message}"
    );
    std::fs::write(&path, "v 0 0 zero\n").unwrap();
    let message = read_obj(&path).unwrap_err().to_string();
    assert!(message.contains("line 1") && message.contains("`zero` is not a number"), "{message}");
}

/// An OBJ written by trimesh (the library most research code exports with) keeps trimesh's
/// vertex order and faces.
#[test]
fn obj_written_by_trimesh_keeps_its_vertex_order() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python =
        std::env::var("RHPIPE_PYTHON").map(std::path::PathBuf::from).unwrap_or_else(|_| root.join(".venv/bin/python"));
    assert!(
        python.exists(),
        "{} not found: run `bash scripts/setup.sh` (it installs trimesh), or set RHPIPE_PYTHON",
        python.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let (obj, expected) = (dir.path().join("trimesh.obj"), dir.path().join("expected.txt"));
    // A shuffled icosphere: faces reference vertices in no particular order.
    let script = format!(
        "import numpy as np, trimesh\nm = trimesh.creation.icosphere(subdivisions=2)\nrng = np.random.default_rng(0)\np = rng.permutation(len(m.vertices))\ninv = np.argsort(p)\nv = m.vertices[p]\nf = inv[m.faces]\nt = trimesh.Trimesh(v, f, process=False)\nt.export('{}')\nnp.savetxt('{}', np.concatenate([v.ravel(), f.ravel()]))\n",
        obj.display(),
        expected.display()
    );
    let out = std::process::Command::new(&python).arg("-c").arg(script).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let values: Vec<f64> =
        std::fs::read_to_string(&expected).unwrap().split_whitespace().map(|x| x.parse().unwrap()).collect();
    let (mesh, _) = read_obj(&obj).unwrap();
    let n = mesh.positions.len();
    assert_eq!(n, 162);
    for (k, p) in mesh.positions.iter().enumerate() {
        for c in 0..3 {
            assert!((f64::from(p[c]) - values[3 * k + c]).abs() < 1e-6, "vertex {k}");
        }
    }
    let faces: Vec<u32> = values[3 * n..].iter().map(|x| *x as u32).collect();
    assert_eq!(mesh.triangles.iter().flatten().copied().collect::<Vec<u32>>(), faces);
}

#[test]
fn a_glb_naming_an_accessor_that_does_not_exist_is_an_error_not_a_panic() {
    // Found by the GLB fuzz target: gltf-json 1.4 panics validating such a file.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.glb");
    write_glb(&icosphere([0.0; 3], 1.0, 1), &path).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let needle = b"\"POSITION\":0";
    let at = bytes.windows(needle.len()).position(|w| w == needle).expect("the writer names POSITION accessor 0");
    bytes[at + needle.len() - 1] = b'9';
    std::fs::write(&path, &bytes).unwrap();
    let err = read_gltf(&path).unwrap_err().to_string();
    assert!(err.contains("m.glb") && err.contains("malformed glTF"), "{err}");
}

#[path = "../../tests/support/png.rs"]
mod png;
use png::declare_png_size;

#[test]
fn a_texture_declaring_too_many_pixels_is_not_decoded() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = textured_quad();
    let glb = dir.path().join("bomb.glb");
    write_glb(&mesh, &glb).unwrap();
    let mut bytes = std::fs::read(&glb).unwrap();
    let at = bytes.windows(8).position(|w| w == b"\x89PNG\r\n\x1a\n").expect("an embedded PNG");
    declare_png_size(&mut bytes, at, 20000, 20000);
    std::fs::write(&glb, &bytes).unwrap();
    let obj = dir.path().join("bomb.obj");
    write_obj(&mesh, &obj).unwrap();
    let png = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "png"))
        .expect("the OBJ's texture");
    let mut bytes = std::fs::read(&png).unwrap();
    declare_png_size(&mut bytes, 0, 20000, 20000);
    std::fs::write(&png, &bytes).unwrap();
    for path in [glb, obj] {
        let (read, report) = read_mesh(&path).unwrap();
        assert!(read.texture.is_none(), "{}", path.display());
        assert!(
            report.warnings.iter().any(|w| w.contains("declares 20000 x 20000 pixels")),
            "{}: {:?}",
            path.display(),
            report.warnings
        );
    }
}
