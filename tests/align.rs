//! `import` + `align` on meshes the test generates: a head-like asymmetric shape per
//! identity, each expression a local deformation of it (a dropped "jaw"), written through
//! a known rigid drift as GLB (one identity) or OBJ (the other). Alignment must undo the
//! drift to 1e-3 without absorbing the jaw motion.

mod support;

use rhpipe_geometry::gltf_io::write_glb;
use rhpipe_geometry::obj::write_obj;
use rhpipe_geometry::shapes::icosphere;
use rhpipe_geometry::{Mesh, Similarity};
use rhpipe_stages::align::{icp, normalization, AlignConfig};
use std::path::Path;
use support::*;

/// An egg with a snout and a brow: no rotational symmetry for ICP to slide along.
fn head(size: f32) -> Mesh {
    let mut mesh = icosphere([0.0; 3], 1.0, 4);
    for p in &mut mesh.positions {
        let snout = 0.45 * (-((p[0] * p[0] + (p[1] + 0.15).powi(2)) / 0.08)).exp() * p[2].max(0.0);
        let brow = 0.12 * (-(((p[1] - 0.45).powi(2) + p[0] * p[0] * 0.3) / 0.02)).exp() * p[2].max(0.0);
        *p = [size * (0.9 * p[0] + 0.1 * p[1] * p[0]), size * (0.8 * p[1] + brow), size * (0.7 * p[2] + snout)];
    }
    mesh.compute_normals();
    mesh
}

/// Expression k: the lower front (the "jaw") drops by an amount growing with k.
fn expression(neutral: &Mesh, k: usize, size: f32) -> Mesh {
    let mut mesh = neutral.clone();
    for p in &mut mesh.positions {
        if p[1] < -0.2 * size && p[2] > 0.1 * size {
            p[1] -= 0.012 * k as f32 * size;
        }
    }
    mesh.compute_normals();
    mesh
}

fn rotation(axis: [f64; 3], degrees: f64) -> [[f64; 3]; 3] {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let [x, y, z] = axis.map(|a| a / n);
    let (s, c) = degrees.to_radians().sin_cos();
    let t = 1.0 - c;
    [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
}

fn drift(k: usize) -> Similarity {
    if k == 0 {
        return Similarity::IDENTITY;
    }
    let f = k as f64;
    Similarity {
        scale: 1.0,
        rotation: rotation([0.3, 1.0, 0.2 * f], 0.4 * f),
        translation: [0.004 * f, -0.003 * f, 0.002 * f],
    }
}

#[test]
fn trimmed_icp_recovers_a_drift_despite_a_large_local_motion() {
    let neutral = head(1.0);
    let normalize = normalization(&neutral);
    let canonical = neutral.transformed(&normalize);
    let device = rhpipe_render::Device::new("verbose=0").unwrap();
    let scene = device.scene(&canonical).unwrap();
    let truth = Similarity { scale: 1.0, rotation: rotation([0.2, 1.0, -0.4], 3.0), translation: [0.02, -0.015, 0.01] };
    let moved = expression(&neutral, 6, 1.0).transformed(&normalize).transformed(&truth);
    let result = icp(&scene, &canonical, &moved, &AlignConfig::default());
    // The recovered transform is the inverse of the drift: compose and compare to identity.
    let residual = result.transform.after(&truth);
    assert!(residual.rotation_angle_deg().to_radians() < 1e-3, "rotation left {} deg", residual.rotation_angle_deg());
    let t = residual.translation;
    assert!((t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt() < 1e-3, "translation left {t:?}");
    // Without trimming, the jaw pulls the fit away (the guard is what makes it work).
    let untrimmed = icp(&scene, &canonical, &moved, &AlignConfig { trim_fraction: 1.0, ..AlignConfig::default() });
    let bad = untrimmed.transform.after(&truth);
    assert!(bad.rotation_angle_deg().to_radians() > residual.rotation_angle_deg().to_radians());
}

fn write_dataset(root: &Path) -> Vec<String> {
    let vocabulary: Vec<String> = std::fs::read_dir(samples().join("images/id000"))
        .unwrap()
        .flatten()
        .map(|e| e.path().file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    // The release vocabulary, in its order.
    let order = rhpipe_stages::release::vocabulary().expressions;
    assert_eq!(vocabulary.len(), order.len());
    for (identity, size, glb) in [("id000", 0.8f32, true), ("id001", 1.7f32, false)] {
        std::fs::create_dir_all(root.join("images").join(identity)).unwrap();
        std::fs::create_dir_all(root.join("meshes").join(identity)).unwrap();
        for expression in &order {
            std::fs::copy(
                samples().join("images").join(identity).join(format!("{expression}.jpg")),
                root.join("images").join(identity).join(format!("{expression}.jpg")),
            )
            .unwrap();
        }
        let neutral = head(size);
        for (k, expression) in order.iter().enumerate() {
            let mut mesh = expression_of(&neutral, k, size).transformed(&drift(k));
            mesh.colors = Some(vec![[0.8, 0.6, 0.4]; mesh.positions.len()]);
            let path = root.join("meshes").join(identity).join(expression);
            if glb {
                write_glb(&mesh, &path.with_extension("glb")).unwrap();
            } else {
                write_obj(&mesh, &path.with_extension("obj")).unwrap();
            }
        }
    }
    order
}

fn expression_of(neutral: &Mesh, k: usize, size: f32) -> Mesh {
    expression(neutral, k, size)
}

#[test]
fn import_and_align_stages_undo_the_drift_of_every_expression() {
    let work = tempfile::tempdir().unwrap();
    let order = write_dataset(work.path());
    let cache = work.path().join("cache");
    let args = [
        "run".to_string(),
        "manifest=manifests/reghead-samples.yaml".into(),
        "stage=align".into(),
        format!("cache={}", cache.display()),
        format!("ingest.root={}", work.path().join("images").display()),
        "ingest.layout=folder".into(),
        format!("import.root={}", work.path().join("meshes").display()),
    ];
    let out = rhpipe_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.contains("align") && out.contains("20 rows"), "{out}");
    let import = read_output(&cache, "import", false);
    assert_eq!(import.iter().map(|b| b.num_rows()).sum::<usize>(), 20);
    let aligned = read_output(&cache, "align", false);
    let ids = column(&aligned, "identity");
    let exprs = column(&aligned, "expression");
    let mut row = 0;
    for batch in &aligned {
        let transforms = batch
            .column_by_name("transform")
            .unwrap()
            .as_any()
            .downcast_ref::<rhpipe_engine::arrow::array::ListArray>()
            .unwrap();
        let scales = batch
            .column_by_name("scale")
            .unwrap()
            .as_any()
            .downcast_ref::<rhpipe_engine::arrow::array::Float64Array>()
            .unwrap();
        for i in 0..batch.num_rows() {
            let identity = ids[row].clone().unwrap();
            let k = order.iter().position(|e| Some(e) == exprs[row].as_ref()).unwrap();
            let size = if identity == "id000" { 0.8 } else { 1.7 };
            let m = transforms.value(i);
            let m = m.as_any().downcast_ref::<rhpipe_engine::arrow::array::Float64Array>().unwrap();
            // transform = normalise ∘ drift⁻¹: applied to a drifted point it must give the
            // normalised undrifted point.
            let neutral = head(size);
            let normalize = normalization(&neutral);
            for probe in [[0.1f32, 0.2, 0.3], [-0.3, 0.1, 0.05], [0.0, -0.2, 0.4]] {
                let drifted = drift(k).apply(probe);
                let got: Vec<f64> = (0..3)
                    .map(|r| (0..3).map(|c| m.value(c * 4 + r) * f64::from(drifted[c])).sum::<f64>() + m.value(12 + r))
                    .collect();
                let want = normalize.apply(probe);
                let err = (0..3).map(|r| (got[r] - f64::from(want[r])).powi(2)).sum::<f64>().sqrt();
                assert!(err < 1e-3 * normalize.scale.max(1.0), "{identity} {}: error {err}", order[k]);
            }
            assert!((scales.value(i) - normalize.scale).abs() < 1e-9);
            row += 1;
        }
    }
    assert_eq!(row, 20);
    // The aligned neutral fits [-0.5, 0.5]^3 with a largest extent of 1.
    let meshes = rhpipe_stages::align::AlignedMesh::read(&aligned).unwrap();
    let row = meshes.iter().find(|r| r.identity == "id001" && r.expression == "open_m_open_e").unwrap();
    let mesh = rhpipe_geometry::encode::decode(row.mesh).unwrap();
    let (lo, hi) = mesh.bounds();
    let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max);
    assert!((extent - 1.0).abs() < 1e-5 && (0..3).all(|k| (lo[k] + hi[k]).abs() < 1e-5));
}

#[test]
fn missing_and_broken_meshes_are_rejected_by_import() {
    let work = tempfile::tempdir().unwrap();
    write_dataset(work.path());
    std::fs::remove_file(work.path().join("meshes/id000/frown.glb")).unwrap();
    std::fs::write(work.path().join("meshes/id001/frown.obj"), "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n").unwrap();
    let cache = work.path().join("cache");
    let args = [
        "run".to_string(),
        "manifest=manifests/reghead-samples.yaml".into(),
        "stage=import".into(),
        format!("cache={}", cache.display()),
        format!("ingest.root={}", work.path().join("images").display()),
        "ingest.layout=folder".into(),
        format!("import.root={}", work.path().join("meshes").display()),
    ];
    rhpipe_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let rejected = read_output(&cache, "import", true);
    let mut got: Vec<(String, String)> = column(&rejected, "identity")
        .into_iter()
        .zip(column(&rejected, "code"))
        .map(|(i, c)| (i.unwrap(), c.unwrap()))
        .collect();
    got.sort();
    assert_eq!(got, vec![("id000".into(), "missing_mesh".into()), ("id001".into(), "invalid_mesh".into())]);
    let messages = column(&rejected, "message");
    assert!(messages.iter().flatten().any(|m| m.contains("frown.obj") && m.contains("zero area")), "{messages:?}");
}
