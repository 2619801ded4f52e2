//! `segment` + `voxelize` on the fixture: unprojected eye voxels against the voxels of
//! eye-labelled triangles, TRELLIS latent import and its checks, and the mask providers'
//! failures.

mod support;

use rhpipe_engine::arrow::array::{Array, Float32Array, ListArray, StringArray, UInt32Array};
use rhpipe_geometry::voxel::voxelize;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use support::*;

/// The fixture and its DAG through `voxelize` (the default segmentation), computed once for
/// this file's tests; each works in a copy of its cache.
fn prepared() -> &'static Path {
    static SHARED: OnceLock<PathBuf> = OnceLock::new();
    support::prepared(&SHARED, "voxelize-fixture", |dir| {
        let out = run(&args_in(dir, dir, "voxelize", &[]));
        assert!(out.lines().any(|l| l.starts_with("voxelize") && l.contains("ran")), "{out}");
    })
}

/// `rhpipe run stage=<stage>` with the cache under `work` and the prepared fixture.
fn base_args(work: &Path, stage: &str, extra: &[&str]) -> Vec<String> {
    args_in(work, prepared(), stage, extra)
}

fn args_in(work: &Path, shared: &Path, stage: &str, extra: &[&str]) -> Vec<String> {
    let fixture = shared.join("fx");
    let mut a = vec![
        "run".to_string(),
        format!("stage={stage}"),
        format!("cache={}", work.join("cache").display()),
        format!("fixture.out={}", fixture.display()),
        format!("ingest.root={}", fixture.join("release").display()),
        format!("import.root={}", fixture.join("meshes").display()),
        format!("filter.annotations=[{}]", fixture.join("annotations.csv").display()),
        "fixture.identities=4".into(),
        "fixture.resolution=44".into(),
        "fixture.image_size=64".into(),
        "segment.image_size=160".into(),
    ];
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn run(args: &[String]) -> String {
    rhpipe_ok(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn list_u32(a: &ListArray, i: usize) -> Vec<u32> {
    a.value(i).as_any().downcast_ref::<UInt32Array>().unwrap().values().to_vec()
}
fn list_f32(a: &ListArray, i: usize) -> Vec<f32> {
    a.value(i).as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec()
}

#[test]
fn unprojected_eye_voxels_match_the_eye_labelled_triangles() {
    // Truth: voxels where most of the surface is on eye-labelled triangles, among those at
    // least one of the 15 views sees (unprojection cannot know the others).
    let work = copy_of_cache(prepared());
    run(&base_args(work.path(), "voxelize", &[]));
    let cache = work.path().join("cache");
    let voxels = read_output(&cache, "voxelize", false);
    let aligned = read_output(&cache, "align", false);
    let meshes = rhpipe_stages::align::AlignedMesh::read(&aligned).unwrap();
    let (mut tp, mut fp, mut fn_) = (0usize, 0usize, 0usize);
    let mut checked = 0;
    let mut unobservable = 0usize;
    let device = rhpipe_render::Device::new("verbose=0").unwrap();
    for batch in &voxels {
        let ids = batch.column_by_name("identity").unwrap().as_any().downcast_ref::<StringArray>().unwrap();
        let exprs = batch.column_by_name("expression").unwrap().as_any().downcast_ref::<StringArray>().unwrap();
        let vox = batch.column_by_name("voxels").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
        let feats = batch.column_by_name("features").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
        let seg = batch.column_by_name("seg").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
        for i in 0..batch.num_rows() {
            let (identity, expression) = (ids.value(i), exprs.value(i));
            let v = list_u32(vox, i);
            let f = list_f32(feats, i);
            let s = list_f32(seg, i);
            assert_eq!(f.len(), v.len() * 8);
            assert_eq!(s.len(), v.len() * 2);
            assert!(v.windows(2).all(|w| w[0] < w[1]), "sorted, distinct");
            // Unit normals in channels 1-3.
            for row in 0..v.len() {
                let n = &f[row * 8 + 1..row * 8 + 4];
                assert!(((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() - 1.0).abs() < 1e-3);
            }
            let bytes = meshes.iter().find(|r| r.identity == identity && r.expression == expression).unwrap().mesh;
            let mesh = rhpipe_geometry::encode::decode(bytes).unwrap();
            // Eye triangles: face label eye (OBJ side-car), or most vertices eye (GLB; the
            // renderer labels a pixel by the nearest vertex).
            let eye_tris: Vec<[u32; 3]> = match (&mesh.face_labels, &mesh.vertex_labels) {
                (Some(faces), _) => {
                    mesh.triangles.iter().zip(faces).filter(|(_, l)| **l == 1).map(|(t, _)| *t).collect()
                }
                (None, Some(labels)) => mesh
                    .triangles
                    .iter()
                    .copied()
                    .filter(|t| t.iter().filter(|&&x| labels[x as usize] == 1).count() >= 2)
                    .collect(),
                _ => panic!("fixture meshes are labelled"),
            };
            // Only voxels some segmentation view can see can be found by unprojection.
            let views: Vec<rhpipe_stages::voxelize::View> = rhpipe_geometry::ViewSet::Segmentation
                .cameras(160, 160)
                .into_iter()
                .map(|camera| rhpipe_stages::voxelize::View { masks: vec![vec![true; 160 * 160]; 2], camera })
                .collect();
            let seen = rhpipe_stages::voxelize::unproject(&device, &mesh, &v, &views, true).unwrap();
            let observable: BTreeSet<u32> =
                v.iter().enumerate().filter(|(row, _)| seen[row * 2] > 0.0).map(|(_, v)| *v).collect();
            // A voxel is an eye voxel when most of the surface inside it is eye-labelled (its
            // triangles' areas shared among the voxels each touches, as in the features).
            let eye_set: BTreeSet<[u32; 3]> = eye_tris.iter().copied().collect();
            let pairs = voxelize(&mesh.positions, &mesh.triangles);
            let mut touches = vec![0u32; mesh.triangles.len()];
            pairs.iter().for_each(|(_, t)| touches[*t as usize] += 1);
            let mut share: std::collections::BTreeMap<u32, (f64, f64)> = Default::default();
            for (voxel, t) in &pairs {
                let tri = mesh.triangles[*t as usize];
                let w = f64::from(mesh.triangle_area(tri)) / f64::from(touches[*t as usize]);
                let e = share.entry(*voxel).or_default();
                e.1 += w;
                if eye_set.contains(&tri) {
                    e.0 += w;
                }
            }
            let all_truth: BTreeSet<u32> =
                share.iter().filter(|(_, (eye, all))| *eye > 0.5 * *all).map(|(v, _)| *v).collect();
            unobservable += all_truth.difference(&observable).count();
            let truth: BTreeSet<u32> = all_truth.intersection(&observable).copied().collect();

            let found: BTreeSet<u32> =
                v.iter().enumerate().filter(|(row, _)| s[row * 2] > 0.5).map(|(_, v)| *v).collect();
            tp += truth.intersection(&found).count();
            fp += found.difference(&truth).count();
            fn_ += truth.difference(&found).count();
            checked += 1;
        }
    }
    let precision = tp as f64 / (tp + fp).max(1) as f64;
    let recall = tp as f64 / (tp + fn_).max(1) as f64;
    println!("eye voxels over {checked} meshes (seg > 0.5, visibility on): precision {precision:.3}, recall {recall:.3} (tp {tp}, fp {fp}, fn {fn_}; {unobservable} eye voxels no view sees left out)");
    assert!(checked >= 10, "{checked}");
    assert!(precision >= 0.9 && recall >= 0.9, "precision {precision:.3}, recall {recall:.3}");
}

fn write_npy(path: &Path, shape: &[usize], values: &[f32], descr: &str) {
    let shape_text = format!("({},)", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", "))
        .replace(",,", ",")
        .replace(",)", if shape.len() == 1 { ",)" } else { ")" });
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend((header.len() as u16).to_le_bytes());
    bytes.extend(header.as_bytes());
    bytes.extend(values.iter().flat_map(|v| v.to_le_bytes()));
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn trellis_latents_are_imported_and_checked() {
    let work = copy_of_cache(prepared());
    run(&base_args(work.path(), "segment", &[]));
    let cache = work.path().join("cache");
    let items: Vec<(String, String)> = {
        let b = read_output(&cache, "align", false);
        column(&b, "identity")
            .into_iter()
            .zip(column(&b, "expression"))
            .map(|(i, e)| (i.unwrap(), e.unwrap()))
            .collect()
    };
    let latents = work.path().join("latents");
    // Channel c of cell (x, y, z) = c + x: constant along y and z, so a voxel's sampled value
    // is c + its (clamped, trilinear) x in latent cells.
    let mut values = Vec::new();
    for c in 0..8 {
        for x in 0..16 {
            for _ in 0..16 * 16 {
                values.push((c + x) as f32);
            }
        }
    }
    for (identity, expression) in &items {
        write_npy(&latents.join(identity).join(format!("{expression}.npy")), &[8, 16, 16, 16], &values, "<f4");
    }
    let (bad_identity, bad_expression) = items[0].clone();
    write_npy(
        &latents.join(&bad_identity).join(format!("{bad_expression}.npy")),
        &[8, 16, 16],
        &values[..8 * 256],
        "<f4",
    );
    let out = run(&base_args(
        work.path(),
        "voxelize",
        &["voxelize.features=latent", &format!("voxelize.latent_root={}", latents.display())],
    ));
    assert!(out.contains("bad_latent"), "{out}");
    let rejected = read_output(&cache, "voxelize", true);
    let message = column(&rejected, "message").into_iter().flatten().find(|m| m.contains(&bad_expression)).unwrap();
    assert!(message.contains("[8, 16, 16]") && message.contains("expected (8, 16, 16, 16)"), "{message}");
    let batches = read_output(&cache, "voxelize", false);
    let b = &batches[0];
    let vox = b.column_by_name("voxels").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
    let feats = b.column_by_name("features").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
    let v = list_u32(vox, 0);
    let f = list_f32(feats, 0);
    for (row, index) in v.iter().enumerate().take(200) {
        let x = rhpipe_geometry::voxel::unlinear(*index)[0] as f32;
        let latent_x = ((x + 0.5) * 16.0 / 64.0 - 0.5).clamp(0.0, 15.0);
        for c in 0..8 {
            assert!(
                (f[row * 8 + c] - (c as f32 + latent_x)).abs() < 1e-4,
                "voxel {index} channel {c}: {}",
                f[row * 8 + c]
            );
        }
    }
    assert_eq!(column(&batches, "feature_source")[0].as_deref(), Some("latent"));
}

/// TRELLIS structured latents as `encode_latent.py` writes them (`np.savez_compressed` of
/// `feats` float32 (N, 8) and `coords` uint8 (N, 3)), made here by numpy: the values land on
/// their voxels; bad dtypes, shapes and coordinates are rejections naming the file.
#[test]
fn trellis_slat_npz_latents_are_read_at_their_coordinates() {
    let work = copy_of_cache(prepared());
    run(&base_args(work.path(), "voxelize", &[]));
    let cache = work.path().join("cache");
    let batches = read_output(&cache, "voxelize", false);
    // Per item its occupied voxels, as a float32 .npy of linear indices for the script. One
    // latent root per case: all good (compressed and stored archives alternating), and per
    // broken kind the same with the second identity's first file broken (a bad latent
    // rejects its whole identity).
    let kinds = ["good", "float64", "shape", "outside", "bomb"];
    let mut jobs = String::new();
    let mut items: Vec<(String, String)> = Vec::new();
    for b in &batches {
        let (ids, exprs) = (
            b.column_by_name("identity").unwrap().as_any().downcast_ref::<StringArray>().unwrap(),
            b.column_by_name("expression").unwrap().as_any().downcast_ref::<StringArray>().unwrap(),
        );
        let vox = b.column_by_name("voxels").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
        for i in 0..b.num_rows() {
            let voxels: Vec<f32> = list_u32(vox, i).iter().map(|v| *v as f32).collect();
            let input = work.path().join(format!("voxels-{}.npy", items.len()));
            write_npy(&input, &[voxels.len()], &voxels, "<f4");
            items.push((ids.value(i).to_string(), exprs.value(i).to_string()));
            for kind in kinds {
                let out = work
                    .path()
                    .join(format!("latents-{kind}"))
                    .join(ids.value(i))
                    .join(format!("{}.npz", exprs.value(i)));
                std::fs::create_dir_all(out.parent().unwrap()).unwrap();
                let first_of_second =
                    items.len() > 1 && items[items.len() - 2].0 != ids.value(i) && items[0].0 != ids.value(i);
                let what = if first_of_second && kind != "good" {
                    kind
                } else if items.len().is_multiple_of(2) {
                    "stored"
                } else {
                    "compressed"
                };
                jobs.push_str(&format!("{} {} {what}\n", input.display(), out.display()));
            }
        }
    }
    let second = items.iter().find(|(i, _)| *i != items[0].0).cloned().expect("two identities");
    let jobs_path = work.path().join("jobs.txt");
    std::fs::write(&jobs_path, jobs).unwrap();
    // Channel c of voxel (x, y, z) is c + x + y / 64; each broken kind breaks one rule.
    // The bomb: a compressed `feats` declaring 10M x 8 float32 (320 MB of zeros, ~0.3 MB
    // deflated) — numpy's own header, streamed into the archive.
    let bomb = "import zipfile\ndef bomb(out, coords):\n    n = 10_000_000\n    header = \"{'descr': '<f4', 'fortran_order': False, 'shape': (%d, 8), }\" % n\n    header += ' ' * (63 - (10 + len(header)) % 64) + '\\n'\n    with zipfile.ZipFile(out, 'w', zipfile.ZIP_DEFLATED) as z:\n        with z.open('feats.npy', 'w', force_zip64=True) as f:\n            f.write(b'\\x93NUMPY\\x01\\x00' + len(header).to_bytes(2, 'little') + header.encode())\n            zeros = bytes(1 << 22)\n            for _ in range(n * 32 // len(zeros) + 1):\n                f.write(zeros)\n        with z.open('coords.npy', 'w') as f:\n            np.save(f, coords)\n";
    let script = format!(
        "import numpy as np\n{bomb}for line in open('{}'):\n    src, out, kind = line.split()\n    v = np.load(src).astype(np.int64)\n    xyz = np.stack([v % 64, (v // 64) % 64, v // 4096], 1)\n    feats = (np.arange(8)[None, :] + xyz[:, :1] + xyz[:, 1:2] / 64.0).astype(np.float32)\n    coords = xyz.astype(np.uint8)\n    if kind == 'float64': feats = feats.astype(np.float64)\n    if kind == 'shape': feats = feats[:, :7]\n    if kind == 'outside': coords[0] = [70, 0, 0]\n    if kind == 'bomb':\n        bomb(out, coords)\n        continue\n    (np.savez if kind == 'stored' else np.savez_compressed)(out, feats=feats, coords=coords)\n",
        jobs_path.display()
    );
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var("RHPIPE_PYTHON").map(PathBuf::from).unwrap_or_else(|_| root.join(".venv/bin/python"));
    assert!(python.exists(), "{} not found: run `bash scripts/setup.sh`, or set RHPIPE_PYTHON", python.display());
    let done = std::process::Command::new(&python).arg("-c").arg(script).output().unwrap();
    assert!(done.status.success(), "{}", String::from_utf8_lossy(&done.stderr));

    let latent_run = |kind: &str| -> u64 {
        let args = base_args(
            work.path(),
            "voxelize",
            &[
                "voxelize.features=latent",
                &format!("voxelize.latent_root={}", work.path().join(format!("latents-{kind}")).display()),
            ],
        );
        let (out, peak_kib) = rhpipe_with_peak_rss(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(out.status.success(), "{kind}: {}", stderr(&out));
        peak_kib
    };
    let mut bomb_peak = 0;
    for (kind, expected) in [
        ("float64", "dtype '<f8'"),
        ("shape", "shape ["),
        ("outside", "outside the 64^3 grid"),
        ("bomb", "declares more than the 2097152 values a latent can hold"),
    ] {
        let peak = latent_run(kind);
        if kind == "bomb" {
            bomb_peak = peak;
        }
        let messages: Vec<String> =
            column(&read_output(&cache, "voxelize", true), "message").into_iter().flatten().collect();
        let m = messages
            .iter()
            .find(|m| m.contains(&format!("{}/{}.npz", second.0, second.1)))
            .unwrap_or_else(|| panic!("{kind}: no rejection in {messages:?}"));
        assert!(m.contains(expected), "{kind}: {m}");
    }
    // The bomb is refused from its header: it costs no more memory than clean latents
    // (it would add its 320 MB, twice, were it inflated).
    let clean_peak = latent_run("good");
    assert!(bomb_peak < clean_peak + 100 * 1024, "peak RSS {bomb_peak} KiB with the bomb, {clean_peak} KiB without");
    let latent = read_output(&cache, "voxelize", false);
    let mut checked = 0;
    for b in &latent {
        let (ids, exprs) = (
            b.column_by_name("identity").unwrap().as_any().downcast_ref::<StringArray>().unwrap(),
            b.column_by_name("expression").unwrap().as_any().downcast_ref::<StringArray>().unwrap(),
        );
        let (vox, feats) = (
            b.column_by_name("voxels").unwrap().as_any().downcast_ref::<ListArray>().unwrap(),
            b.column_by_name("features").unwrap().as_any().downcast_ref::<ListArray>().unwrap(),
        );
        for i in 0..b.num_rows() {
            if !items.iter().any(|(id, e)| id == ids.value(i) && e == exprs.value(i)) {
                continue;
            }
            let (v, f) = (list_u32(vox, i), list_f32(feats, i));
            for (row, index) in v.iter().enumerate() {
                let [x, y, _] = rhpipe_geometry::voxel::unlinear(*index);
                for c in 0..8 {
                    let expected = c as f32 + x as f32 + y as f32 / 64.0;
                    assert!(
                        (f[row * 8 + c] - expected).abs() < 1e-5,
                        "voxel {index} channel {c}: {} vs {expected}",
                        f[row * 8 + c]
                    );
                }
            }
            checked += 1;
        }
    }
    assert_eq!(checked, items.len(), "every item, from compressed and stored archives");
    assert_eq!(column(&latent, "feature_source")[0].as_deref(), Some("latent"));
}

#[test]
fn mask_providers_report_their_failures() {
    let work = copy_of_cache(prepared());
    run(&base_args(work.path(), "align", &[]));
    let cache = work.path().join("cache");
    let codes = |extra: &[&str]| -> Vec<String> {
        run(&base_args(work.path(), "segment", extra));
        let mut c: Vec<String> = column(&read_output(&cache, "segment", true), "code").into_iter().flatten().collect();
        c.sort();
        c.dedup();
        c
    };
    let empty_masks = work.path().join("no-masks");
    std::fs::create_dir_all(&empty_masks).unwrap();
    assert_eq!(
        codes(&["segment.provider=files", &format!("segment.masks={}", empty_masks.display())]),
        vec!["missing_mask"]
    );
    let work_dir = format!("segment.work_dir={}", work.path().join("seg-work").display());
    assert_eq!(
        codes(&["segment.provider=command", "segment.command='echo broken >&2; exit 3'", &work_dir]),
        vec!["segmenter_failed"]
    );
    let messages = column(&read_output(&cache, "segment", true), "message");
    assert!(messages.iter().flatten().any(|m| m.contains("broken") && m.contains("exit status: 3")), "{messages:?}");
    assert_eq!(
        codes(&["segment.provider=command", "segment.command='true'", &work_dir]),
        vec!["segmenter_wrote_nothing"]
    );
    assert_eq!(
        codes(&["segment.provider=command", "segment.command='sleep 5'", "segment.timeout_s=0.2", &work_dir]),
        vec!["segmenter_failed"]
    );
    let messages = column(&read_output(&cache, "segment", true), "message");
    assert!(messages.iter().flatten().any(|m| m.contains("did not finish within")), "{messages:?}");
}
