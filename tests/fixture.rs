//! The built-in fixture: determinism, ground truth lying on the reconstructions, the planted
//! broken mesh, annotator filtering with `require_complete`, and the default DAG end to end.

mod support;

use rhpipe_geometry::{read_mesh, Similarity};
use std::path::Path;
use support::*;

fn generate(out: &Path, seed: u64) {
    rhpipe_ok(&[
        "fixture",
        &format!("fixture.out={}", out.display()),
        "fixture.identities=3",
        &format!("fixture.seed={seed}"),
        "fixture.resolution=40",
        "fixture.image_size=64",
        "fixture.texture_size=32",
    ]);
}

fn files(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = walkdir::WalkDir::new(root)
        .sort_by_file_name()
        .into_iter()
        .flatten()
        .filter(|e| e.file_type().is_file())
        .map(|e| (e.path().strip_prefix(root).unwrap().display().to_string(), std::fs::read(e.path()).unwrap()))
        .collect();
    out.sort();
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_heads() {
    let work = tempfile::tempdir().unwrap();
    generate(&work.path().join("a"), 11);
    generate(&work.path().join("b"), 11);
    generate(&work.path().join("c"), 12);
    let (a, b, c) = (files(&work.path().join("a")), files(&work.path().join("b")), files(&work.path().join("c")));
    assert!(a.len() > 90, "{}", a.len());
    assert_eq!(a, b, "same seed: bit-identical files");
    let mesh_a = a.iter().find(|(p, _)| p == "meshes/id000/close_m_o_e.glb").unwrap();
    let mesh_c = c.iter().find(|(p, _)| p == "meshes/id000/close_m_o_e.glb").unwrap();
    assert_ne!(mesh_a.1, mesh_c.1, "another seed: other heads");
    // The release layout is the real one: ingest reads it with checksums verified.
    let cache = work.path().join("cache");
    let out = rhpipe_ok(&[
        "run",
        "manifest=manifests/fixture.yaml",
        "stage=ingest",
        "fixture.generate=false",
        &format!("cache={}", cache.display()),
        &format!("ingest.root={}", work.path().join("a/release").display()),
    ]);
    assert!(out.contains("30 rows") && out.contains(" 0 rejected"), "{out}");
}

#[test]
fn ground_truth_vertices_lie_on_the_reconstructed_surface() {
    let work = tempfile::tempdir().unwrap();
    let out = work.path().join("fx");
    generate(&out, 5);
    let truth: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("truth.json")).unwrap()).unwrap();
    let device = rhpipe_render::Device::new("verbose=0").unwrap();
    let step = 2.0 * 0.62 / 39.0; // the neutral's grid spacing at resolution 40
    for (index, identity) in ["id000", "id002"].iter().enumerate() {
        let drifts = &truth["identities"][index * 2]["drift"];
        for expression in ["open_m_open_e", "close_m_close_e", "close_m_smile", "frown"] {
            let (gt, _) =
                read_mesh(&out.join("ground_truth").join(identity).join(format!("{expression}.glb"))).unwrap();
            let (recon, _) = read_mesh(&out.join("meshes").join(identity).join(format!("{expression}.glb"))).unwrap();
            let (neutral_gt, _) =
                read_mesh(&out.join("ground_truth").join(identity).join("open_m_open_e.glb")).unwrap();
            assert_eq!(gt.positions.len(), neutral_gt.positions.len(), "ground truth has the neutral's topology");
            assert_eq!(gt.triangles, neutral_gt.triangles);
            // Undo the drift the generator applied (recorded in truth.json).
            let m: Vec<f64> = drifts.as_array().unwrap().iter().find(|d| d["expression"] == expression).unwrap()
                ["matrix"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let drift = Similarity {
                scale: 1.0,
                rotation: [[m[0], m[4], m[8]], [m[1], m[5], m[9]], [m[2], m[6], m[10]]],
                translation: [m[12], m[13], m[14]],
            };
            let scene = device.scene(&recon).unwrap();
            let (mut sum, mut worst, mut far) = (0.0f64, 0.0f32, 0usize);
            for p in &gt.positions {
                let (_, _, d) = scene.closest_point(drift.apply(*p), 1.0).unwrap();
                sum += f64::from(d);
                worst = worst.max(d);
                far += usize::from(d > 2.0 * step);
            }
            let mean = sum / gt.positions.len() as f64;
            eprintln!(
                "{identity} {expression}: mean {:.3} cells, worst {:.2} cells, {:.2}% beyond 2 cells",
                mean / f64::from(step),
                worst / step,
                100.0 * far as f64 / gt.positions.len() as f64
            );
            assert!(mean < 0.15 * f64::from(step), "{identity} {expression}: mean {mean} vs step {step}");
            // The re-meshing tolerance: both surfaces are surface-nets extractions (the ground
            // truth of the neutral's grid, moved by the field; the reconstruction of its own),
            // each within a grid cell of the true surface, so they agree within two cells
            // almost everywhere. Not where the expression closes a gap thinner than the
            // reconstruction's cell (lips pressed together over the emptied cavity, a lid over
            // the eyeball): there the reconstruction merges the two sides, as real ones do, and
            // the hidden ground-truth vertices lie inside it.
            assert!(
                far as f64 / (gt.positions.len() as f64) < 0.03,
                "{identity} {expression}: {far} vertices beyond two cells"
            );
        }
    }
}

#[test]
fn default_fixture_dag_end_to_end_rejects_the_planted_mesh_and_reruns_nothing() {
    let work = tempfile::tempdir().unwrap();
    let fixture = work.path().join("fx");
    let args = |extra: &[&str]| {
        let mut a = vec![
            "run".to_string(),
            format!("cache={}", work.path().join("cache").display()),
            format!("fixture.out={}", fixture.display()),
            format!("ingest.root={}", fixture.join("release").display()),
            format!("import.root={}", fixture.join("meshes").display()),
            format!("filter.annotations=[{}]", fixture.join("annotations.csv").display()),
            format!("register.ground_truth={}", fixture.join("ground_truth").display()),
            format!("report.out={}", work.path().join("report").display()),
            "fixture.identities=6".into(),
            "fixture.resolution=40".into(),
            "fixture.image_size=64".into(),
            "register.anchors=500".into(),
            "register.queries=5000".into(),
            "register.target_samples=15000".into(),
            "evaluate.image_size=64".into(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let first = args(&[]);
    let out = rhpipe_ok(&first.iter().map(String::as_str).collect::<Vec<_>>());
    for stage in
        ["ingest", "catalog", "import", "filter", "align", "segment", "voxelize", "register", "evaluate", "report"]
    {
        assert!(out.lines().any(|l| l.starts_with(stage) && l.contains("ran")), "{stage} ran: {out}");
    }
    let cache = work.path().join("cache");
    let import_rejections = read_output(&cache, "import", true);
    let rejected: Vec<(Option<String>, Option<String>, Option<String>)> = column(&import_rejections, "identity")
        .into_iter()
        .zip(column(&import_rejections, "expression"))
        .zip(column(&import_rejections, "code"))
        .map(|((i, e), c)| (i, e, c))
        .collect();
    assert_eq!(rejected, vec![(Some("id001".into()), Some("frown".into()), Some("invalid_mesh".into()))]);
    let message = column(&import_rejections, "message")[0].clone().unwrap();
    assert!(message.contains("frown.obj") && message.contains("out of bounds"), "{message}");
    // Filtering: id002 rejected by two of three annotators; id001 lost at import (its broken
    // mesh, also flagged by two annotators); single dissenting votes never drop an item.
    let filtered = ingested_identities_of(&cache, "filter");
    assert_eq!(filtered, ["id000", "id003", "id004", "id005"], "{filtered:?}");
    assert_eq!(ingested_identities_of(&cache, "align"), filtered);
    // A second run does no work.
    let again = rhpipe_ok(&first.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(again.matches("fresh: nothing to do").count(), 10, "{again}");
    assert!(work.path().join("report/index.html").is_file(), "the run goes through the report");
    // A second annotation file rejects id004's smile mesh (two of three): require_complete
    // drops id004 altogether; without it, id004 keeps its other nine expressions.
    let extra = work.path().join("second_pass.csv");
    std::fs::write(&extra, "identity,expression,target,annotator,verdict,reason,time\nid004,close_m_smile,mesh,ann_b,reject,artefact,1\nid004,close_m_smile,mesh,ann_c,reject,artefact,2\n").unwrap();
    let both = format!("filter.annotations=[{},{}]", fixture.join("annotations.csv").display(), extra.display());
    rhpipe_ok(&args(&[&both, "stage=filter"]).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(ingested_identities_of(&cache, "filter"), ["id000", "id003", "id005"]);
    rhpipe_ok(
        &args(&[&both, "stage=filter", "filter.require_complete=false"]).iter().map(String::as_str).collect::<Vec<_>>(),
    );
    let lenient = read_output(&cache, "filter", false);
    let id004: Vec<String> = column(&lenient, "identity")
        .into_iter()
        .zip(column(&lenient, "expression"))
        .filter(|(i, _)| i.as_deref() == Some("id004"))
        .filter_map(|(_, e)| e)
        .collect();
    assert_eq!(id004.len(), 9, "{id004:?}");
    assert!(!id004.contains(&"close_m_smile".to_string()));
}

fn ingested_identities_of(cache: &Path, stage: &str) -> Vec<String> {
    let mut ids: Vec<String> = column(&read_output(cache, stage, false), "identity").into_iter().flatten().collect();
    ids.sort();
    ids.dedup();
    ids
}
