//! Numbers a user can trust on what they bring: a ground truth scores only the
//! reconstructions it was made for, and an expression equal to its neutral (an exact
//! render) keeps Table 1 finite. One small fixture (6 heads, 44³ reconstructions, 64 px
//! evaluation), its DAG run twice: as generated, then with one identity's meshes replaced
//! by one foreign scan for every expression.

mod support;

use rhpipe_engine::arrow::array::{Array, Float32Array, Float64Array, StringArray};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use std::collections::BTreeMap;
use std::path::Path;
use support::*;

/// The identity whose meshes are replaced (a GLB identity the annotators accept).
const REPLACED: &str = "id004";

fn args(work: &Path, meshes: &Path) -> Vec<String> {
    let fixture = work.join("fx");
    [
        "run".to_string(),
        "stage=report".into(),
        format!("cache={}", work.join("cache").display()),
        format!("fixture.out={}", fixture.display()),
        "fixture.identities=6".into(),
        "fixture.resolution=44".into(),
        "fixture.image_size=64".into(),
        "segment.image_size=160".into(),
        format!("ingest.root={}", fixture.join("release").display()),
        format!("import.root={}", meshes.display()),
        format!("filter.annotations=[{}]", fixture.join("annotations.csv").display()),
        format!("register.ground_truth={}", fixture.join("ground_truth").display()),
        "register.methods=[identity]".into(),
        "evaluate.image_size=64".into(),
        format!("report.out={}", work.join("report").display()),
    ]
    .into()
}

fn strings<'a>(b: &'a RecordBatch, name: &str) -> &'a StringArray {
    b.column_by_name(name).unwrap().as_any().downcast_ref::<StringArray>().unwrap()
}

/// (identity, expression) -> gt_error (None where null) of `register`'s rows.
fn gt_errors(cache: &Path) -> BTreeMap<(String, String), Option<f32>> {
    let mut out = BTreeMap::new();
    for b in read_output(cache, "register", false) {
        let gt = b.column_by_name("gt_error").unwrap().as_any().downcast_ref::<Float32Array>().unwrap();
        for i in 0..b.num_rows() {
            out.insert(
                (strings(&b, "identity").value(i).to_string(), strings(&b, "expression").value(i).to_string()),
                gt.is_valid(i).then(|| gt.value(i)),
            );
        }
    }
    out
}

#[test]
fn a_foreign_mesh_gets_no_ground_truth_score_and_an_exact_render_keeps_table_1_finite() {
    let work = tempfile::tempdir().unwrap();
    let fixture_meshes = work.path().join("fx/meshes");
    rhpipe_ok(&args(work.path(), &fixture_meshes).iter().map(String::as_str).collect::<Vec<_>>());
    let clean = gt_errors(&work.path().join("cache"));
    assert!(
        clean.keys().any(|(i, _)| i == REPLACED),
        "{REPLACED} reaches register: {:?}",
        clean.keys().collect::<Vec<_>>()
    );
    assert!(clean.values().all(Option::is_some), "every identity of the fixture has its truth: {clean:?}");

    // A third-party scan in place of one identity: another head's neutral for every
    // expression (so each of its expressions also equals its neutral).
    let meshes = work.path().join("meshes");
    copy_tree(&fixture_meshes, &meshes);
    let scan = std::fs::read(fixture_meshes.join("id000/open_m_open_e.glb")).unwrap();
    for entry in std::fs::read_dir(meshes.join(REPLACED)).unwrap().flatten() {
        std::fs::write(entry.path(), &scan).unwrap();
    }
    let out = rhpipe(&args(work.path(), &meshes).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.status.success(), "{}", stderr(&out));
    let log = stderr(&out);
    assert!(
        log.contains(&format!(
            "identity {REPLACED}: no ground-truth score: the truth was made for another `open_m_open_e` reconstruction"
        )),
        "{log}"
    );

    let replaced = gt_errors(&work.path().join("cache"));
    for (key, error) in &replaced {
        match key.0 == REPLACED {
            true => assert!(error.is_none(), "{key:?}: a truth scored against meshes it does not belong to"),
            false => assert_eq!(error, &clean[key], "{key:?}: the other identities' scores are unchanged"),
        }
    }

    // The replaced identity's `identity` predictions render exactly like their targets:
    // PSNR at its ceiling, not `inf`, and Table 1 is finite.
    let evaluate = read_output(&work.path().join("cache"), "evaluate", false);
    let mut exact = 0;
    for b in &evaluate {
        let psnr = b.column_by_name("psnr").unwrap().as_any().downcast_ref::<Float64Array>().unwrap();
        for i in 0..b.num_rows() {
            assert!(
                psnr.value(i).is_finite() && psnr.value(i) <= rhpipe_metrics::PSNR_CEILING_DB,
                "psnr {}",
                psnr.value(i)
            );
            exact += usize::from(
                strings(b, "identity").value(i) == REPLACED && psnr.value(i) == rhpipe_metrics::PSNR_CEILING_DB,
            );
        }
    }
    assert!(exact > 0, "the replaced identity's renders are exact");
    let table = std::fs::read_to_string(work.path().join("report/table1.csv")).unwrap();
    assert!(!table.contains("inf") && !table.contains("NaN"), "{table}");
}
