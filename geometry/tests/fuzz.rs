//! Fuzz targets of the mesh readers (property tests, bounded: `PROPTEST_CASES` raises the
//! count). Whatever the bytes, `read_obj` / `read_gltf` return a mesh or an error naming
//! the file — never a panic, never a mesh with an out-of-range index or a non-finite vertex.

use proptest::prelude::*;
use rhpipe_geometry::gltf_io::{read_gltf, write_glb};
use rhpipe_geometry::obj::read_obj;
use rhpipe_geometry::shapes::icosphere;
use rhpipe_geometry::Mesh;
use std::path::Path;

fn check(result: Result<(Mesh, rhpipe_geometry::MeshReport), rhpipe_geometry::MeshError>, path: &Path) {
    match result {
        Ok((mesh, _)) => {
            let n = mesh.positions.len() as u32;
            assert!(mesh.triangles.iter().flatten().all(|&i| i < n));
            assert!(mesh.positions.iter().flatten().all(|c| c.is_finite()));
        }
        Err(e) => assert!(e.to_string().contains(&path.display().to_string()), "{e}"),
    }
}

/// One OBJ-like line: keywords with numbers, indices (also negative, slashed), or junk.
fn obj_line() -> impl Strategy<Value = String> {
    let number = prop_oneof![
        (-1e3f32..1e3).prop_map(|f| f.to_string()),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("1e40".to_string()),
        "[a-z]{1,3}"
    ];
    let index = prop_oneof![
        (-12i64..12).prop_map(|i| i.to_string()),
        (-12i64..12, -12i64..12).prop_map(|(a, b)| format!("{a}/{b}")),
        (-12i64..12).prop_map(|a| format!("{a}//1")),
        Just("/".to_string())
    ];
    prop_oneof![
        4 => prop::collection::vec(number.clone(), 0..7).prop_map(|v| format!("v {}", v.join(" "))),
        1 => prop::collection::vec(number, 0..3).prop_map(|v| format!("vt {}", v.join(" "))),
        4 => prop::collection::vec(index, 0..6).prop_map(|v| format!("f {}", v.join(" "))),
        1 => "[ -~]{0,20}",
        1 => Just("mtllib missing.mtl".to_string()),
    ]
}

#[path = "../../pipeline/engine/tests/common/fixed_seed.rs"]
mod common;
use common::fixed_seed;

proptest! {
    #![proptest_config(fixed_seed(256))]

    #[test]
    fn obj_reader_never_panics(lines in prop::collection::vec(obj_line(), 0..40)) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.obj");
        std::fs::write(&path, lines.join("\n")).unwrap();
        check(read_obj(&path), &path);
    }

    #[test]
    fn obj_reader_never_panics_on_bytes(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.obj");
        std::fs::write(&path, &bytes).unwrap();
        check(read_obj(&path), &path);
    }

    #[test]
    fn glb_reader_never_panics_on_a_mutated_file(flips in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..8), cut in any::<prop::sample::Index>(), truncate in any::<bool>()) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.glb");
        write_glb(&icosphere([0.0; 3], 1.0, 1), &path).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        for (at, value) in &flips {
            let i = at.index(bytes.len());
            bytes[i] ^= value;
        }
        if truncate {
            bytes.truncate(cut.index(bytes.len()));
        }
        std::fs::write(&path, &bytes).unwrap();
        check(read_gltf(&path), &path);
    }

    #[test]
    fn gltf_reader_never_panics_on_bytes(bytes in prop::collection::vec(any::<u8>(), 0..300), glb in any::<bool>()) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(if glb { "m.glb" } else { "m.gltf" });
        std::fs::write(&path, &bytes).unwrap();
        check(read_gltf(&path), &path);
    }
}
