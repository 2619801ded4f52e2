//! `rhpipe retarget` end to end: a small fixture DAG through `register` (an imported method
//! of blendshapes made here from each reconstructed neutral: corresponded, cheap), the synthetic take
//! in, the weights table, one animated GLB per identity (valid for the Khronos validator,
//! read back with exactly the weights and rotations of the table) and the strip out.

mod support;

use rhpipe_engine::arrow::array::{Array, Float32Array, UInt32Array};
use std::path::Path;
use support::*;

fn dag(work: &Path) -> Vec<String> {
    let fixture = work.join("fx");
    vec![
        format!("cache={}", work.join("cache").display()),
        format!("fixture.out={}", fixture.display()),
        "fixture.identities=6".into(),
        "fixture.resolution=44".into(),
        "fixture.image_size=64".into(),
        "segment.image_size=160".into(),
        format!("ingest.root={}", fixture.join("release").display()),
        format!("import.root={}", fixture.join("meshes").display()),
        format!("filter.annotations=[{}]", fixture.join("annotations.csv").display()),
        format!("+register.imported.moved='{}/{{identity}}/{{expression}}.glb'", work.join("moved").display()),
        "register.methods=[moved]".into(),
    ]
}

fn run(command: &str, work: &Path, extra: &[String]) -> std::process::Output {
    let mut args = vec![command.to_string()];
    args.extend(dag(work));
    args.extend(extra.iter().cloned());
    rhpipe(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn floats(batch: &rhpipe_engine::arrow::record_batch::RecordBatch, name: &str) -> Vec<Option<f32>> {
    let a = batch.column_by_name(name).unwrap_or_else(|| panic!("column {name}"));
    let a = a.as_any().downcast_ref::<Float32Array>().unwrap();
    (0..a.len()).map(|i| a.is_valid(i).then(|| a.value(i))).collect()
}

/// Per expression a copy of the neutral whose lower half is moved down by the expression's
/// own amount: a corresponded blendshape set with visible motion.
fn lower_half_moved(k: usize, _: &str, mesh: &rhpipe_geometry::Mesh) -> rhpipe_geometry::Mesh {
    let (lo, hi) = mesh.bounds();
    let middle = 0.5 * (lo[1] + hi[1]);
    let expressions = rhpipe_stages::release::vocabulary().expressions.len();
    let shift = 0.03 * (hi[1] - lo[1]) * k as f32 / expressions as f32;
    mesh.with_positions(
        mesh.positions.iter().map(|p| if p[1] < middle { [p[0], p[1] - shift, p[2]] } else { *p }).collect(),
    )
}

#[test]
fn a_take_drives_every_identity_into_animated_glbs_a_table_and_a_strip() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let stage = |name: &str| {
        let mut args = vec!["run".to_string(), format!("stage={name}")];
        args.extend(dag(w));
        rhpipe_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    };
    stage("import");
    write_blendshape_method(&w.join("fx/meshes"), &w.join("moved"), lower_half_moved);
    stage("register");
    let take = w.join("take.csv");
    rhpipe_ok(&["retarget-take", &format!("out={}", take.display())]);
    let out = w.join("out");
    let done = run(
        "retarget",
        w,
        &[
            "method=moved".into(),
            format!("input={}", take.display()),
            "frames=4".into(),
            "size=96".into(),
            format!("out={}", out.display()),
        ],
    );
    assert!(done.status.success(), "{}\n{}", stdout(&done), stderr(&done));
    let glbs: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "glb"))
        .collect();
    assert!(glbs.len() >= 3, "{glbs:?}");

    // The table: one row a frame, a column a vocabulary target, the head's quaternion.
    let table = rhpipe_engine::store::read_parquet(&out.join("weights.parquet")).unwrap();
    let batch = rhpipe_engine::arrow::compute::concat_batches(&table[0].schema(), &table).unwrap();
    assert_eq!(batch.num_rows(), 360);
    let frames = batch.column_by_name("frame").unwrap().as_any().downcast_ref::<UInt32Array>().unwrap().clone();
    assert_eq!(frames.value(359), 359);
    let targets: Vec<String> = rhpipe_stages::release::vocabulary().expressions[1..].to_vec();
    let csv = std::fs::read_to_string(out.join("weights.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    assert_eq!(header[2..header.len() - 4], targets.iter().map(String::as_str).collect::<Vec<_>>()[..]);

    // The table opens in pyarrow, polars and duckdb as written.
    let python = std::env::var("RHPIPE_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|_| repo_root().join(".venv/bin/python"));
    let readers = std::process::Command::new(&python)
        .arg("-c")
        .arg(
            "import sys, pyarrow.parquet as pq, polars as pl, duckdb\n\
             p = sys.argv[1]\n\
             a = pq.read_table(p); b = pl.read_parquet(p)\n\
             c = duckdb.sql(f\"select count(*), max(frame) from read_parquet('{p}')\").fetchall()[0]\n\
             assert a.num_rows == b.height == c[0] == 360 and c[1] == 359, (a.num_rows, b.height, c)\n\
             assert a.column('close_m_smile').to_pylist() == b['close_m_smile'].to_list()\n\
             print('ok')",
        )
        .arg(out.join("weights.parquet"))
        .output()
        .unwrap_or_else(|e| panic!("{}: {e} (scripts/setup.sh makes it)", python.display()));
    assert!(readers.status.success(), "{}", String::from_utf8_lossy(&readers.stderr));

    // Each GLB: valid, and its animation is the table, exactly.
    for glb in &glbs {
        let validator = std::process::Command::new("node")
            .arg(repo_root().join("scripts/validate_gltf.js"))
            .arg(glb)
            .output()
            .expect("node is needed for the glTF validator (scripts/setup.sh installs it)");
        assert!(validator.status.success(), "{}: {}", glb.display(), String::from_utf8_lossy(&validator.stdout));
        let (document, buffers, _) = gltf::import(glb).unwrap();
        let animation = document.animations().next().expect("an animation");
        let mut channels = 0;
        for channel in animation.channels() {
            let reader = channel.reader(|b| Some(&buffers[b.index()]));
            let times: Vec<f32> = reader.read_inputs().unwrap().collect();
            assert_eq!(times, floats(&batch, "time").into_iter().flatten().collect::<Vec<_>>());
            match reader.read_outputs().unwrap() {
                gltf::animation::util::ReadOutputs::MorphTargetWeights(weights) => {
                    assert_eq!(channel.target().node().mesh().map(|m| m.index()), Some(0));
                    let weights: Vec<f32> = weights.into_f32().collect();
                    for (t, name) in targets.iter().enumerate() {
                        let column: Vec<f32> = floats(&batch, name).into_iter().flatten().collect();
                        let written: Vec<f32> = weights.iter().skip(t).step_by(targets.len()).copied().collect();
                        assert_eq!(written, column, "{}: {name}", glb.display());
                    }
                }
                gltf::animation::util::ReadOutputs::Rotations(rotations) => {
                    let node = channel.target().node();
                    assert!(node.children().any(|c| c.mesh().is_some()), "the pose turns the mesh's parent");
                    let rotations: Vec<[f32; 4]> = rotations.into_f32().collect();
                    let head: Vec<[f32; 4]> = (0..360)
                        .map(|i| ["head_x", "head_y", "head_z", "head_w"].map(|c| floats(&batch, c)[i].unwrap()))
                        .collect();
                    assert_eq!(rotations, head);
                }
                _ => panic!("unexpected channel"),
            }
            channels += 1;
        }
        assert_eq!(channels, 2);
    }

    // The strip: a row per identity, a column per shown frame, and the frames differ.
    let strip = image::open(out.join("strip.png")).unwrap().to_rgb8();
    assert_eq!((strip.width(), strip.height()), (4 * 96, glbs.len() as u32 * 96));
    let cell = |c: u32| image::imageops::crop_imm(&strip, c * 96, 0, 96, 96).to_image();
    assert_ne!(cell(0).as_raw(), cell(1).as_raw(), "frame 0 (rest) and frame 120 (after the blink) differ");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("retarget.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 360);
    assert_eq!(summary["pose"], true);

    // The mapping alone, one identity; and what a user gets wrong.
    let one = &glbs[0].file_stem().unwrap().to_string_lossy().to_string();
    let mapped = run(
        "retarget",
        w,
        &[
            "method=moved".into(),
            format!("identity={one}"),
            "model=none".into(),
            format!("input={}", take.display()),
            format!("out={}", w.join("mapped").display()),
        ],
    );
    assert!(mapped.status.success(), "{}", stderr(&mapped));
    let unknown = run(
        "retarget",
        w,
        &[
            "method=moved".into(),
            "identity=nobody".into(),
            format!("input={}", take.display()),
            format!("out={}", w.join("x").display()),
        ],
    );
    assert!(
        !unknown.status.success() && stderr(&unknown).contains("no blendshapes for identity nobody"),
        "{}",
        stderr(&unknown)
    );
    let broken = w.join("broken.csv");
    let text = std::fs::read_to_string(&take).unwrap().replacen(",0.6,", ",1.7,", 1);
    std::fs::write(&broken, text).unwrap();
    let bad = run(
        "retarget",
        w,
        &["method=moved".into(), format!("input={}", broken.display()), format!("out={}", w.join("y").display())],
    );
    assert!(!bad.status.success() && stderr(&bad).contains("broken.csv, line"), "{}", stderr(&bad));
}
