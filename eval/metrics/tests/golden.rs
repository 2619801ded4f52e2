//! The metrics against the values their reference implementations computed
//! (`tests/golden/make_golden.py` at the repository root; inputs in `tests/golden/inputs`).

use rhpipe_geometry::Vec3;
use rhpipe_metrics::*;
use std::path::PathBuf;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden")
}

fn json() -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(golden_dir().join("golden.json")).unwrap()).unwrap()
}

fn f32s(name: &str) -> Vec<f32> {
    std::fs::read(golden_dir().join("inputs").join(format!("{name}.bin")))
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}
fn vec3s(name: &str) -> Vec<Vec3> {
    f32s(name).chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}
fn mask(name: &str) -> Vec<bool> {
    std::fs::read(golden_dir().join("inputs").join(format!("{name}.bin"))).unwrap().iter().map(|&b| b != 0).collect()
}
fn expect(name: &str) -> f64 {
    json()["values"][name].as_f64().unwrap()
}
fn size() -> (usize, usize) {
    let shape = json()["inputs"]["target_rgb"]["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect::<Vec<_>>();
    (shape[1], shape[0])
}

#[track_caller]
fn close(actual: f64, expected: f64, tolerance: f64) {
    assert!((actual - expected).abs() <= tolerance, "{actual} vs reference {expected} (tolerance {tolerance})");
}

#[test]
fn psnr_matches_skimage() {
    close(psnr(&vec3s("pred_rgb"), &vec3s("target_rgb")), expect("psnr"), 1e-5);
    assert_eq!(json()["values"]["psnr_identical"], "inf");
    assert_eq!(psnr(&vec3s("target_rgb"), &vec3s("target_rgb")), f64::INFINITY);
    // What evaluation records: identical renders at the ceiling, the rest as scikit-image.
    assert_eq!(psnr_capped(&vec3s("target_rgb"), &vec3s("target_rgb")), PSNR_CEILING_DB);
    assert_eq!(psnr_capped(&vec3s("pred_rgb"), &vec3s("target_rgb")), psnr(&vec3s("pred_rgb"), &vec3s("target_rgb")));
}

#[test]
fn ssim_matches_3dgs_and_skimage() {
    let (w, h) = size();
    let (p, t) = (vec3s("pred_rgb"), vec3s("target_rgb"));
    close(ssim(&p, &t, w, h, SsimMode::Gs3d), expect("ssim_3dgs"), 1e-5);
    close(ssim(&p, &t, w, h, SsimMode::Skimage), expect("ssim_skimage"), 1e-5);
    close(ssim(&t, &t, w, h, SsimMode::Gs3d), 1.0, 1e-12);
}

#[test]
fn chamfer_matches_ckdtree() {
    let (p, g) = (vec3s("points_pred"), vec3s("points_target"));
    close(chamfer(&p, &g, false).unwrap(), expect("chamfer"), 1e-4);
    close(chamfer(&p, &g, true).unwrap(), expect("chamfer_squared"), 1e-4);
    assert_eq!(chamfer(&g, &g, false), Some(0.0));
    assert_eq!(chamfer(&[], &g, false), None);
}

#[test]
fn depth_normal_and_iou_match_numpy() {
    let (hp, ht) = (mask("hit_pred"), mask("hit_target"));
    close(depth_error(&f32s("depth_pred"), &f32s("depth_target"), &hp, &ht).unwrap(), expect("depth_error"), 1e-5);
    let (np, nt) = (vec3s("normal_pred"), vec3s("normal_target"));
    close(normal_consistency(&np, &nt, &hp, &ht, false).unwrap(), expect("normal_consistency"), 1e-5);
    close(normal_consistency(&np, &nt, &hp, &ht, true).unwrap(), expect("normal_consistency_signed"), 1e-5);
    close(silhouette_iou(&hp, &ht), expect("silhouette_iou"), 1e-5);
}

#[test]
fn the_reference_script_reproduces_the_committed_values() {
    let root = golden_dir().join("../..");
    let python = std::env::var("RHPIPE_PYTHON").map(PathBuf::from).unwrap_or_else(|_| root.join(".venv/bin/python"));
    assert!(
        python.exists(),
        "{} not found: run `bash scripts/setup.sh` (it installs tests/golden/requirements.txt), or set RHPIPE_PYTHON",
        python.display()
    );
    let out =
        std::process::Command::new(&python).arg(golden_dir().join("make_golden.py")).arg("--check").output().unwrap();
    assert!(
        out.status.success(),
        "make_golden.py --check: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
