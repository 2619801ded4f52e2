//! `register` on the built-in fixture: identity and optim against the ground truth, an
//! imported method (another topology, one prediction missing), the anchor-draw robustness,
//! thread-count determinism, the GLB export under the Khronos validator, and `blend`.

mod support;

use rhpipe_engine::arrow::array::{Array, BinaryArray, BooleanArray, Float32Array, Float64Array, StringArray};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use support::*;

/// The suite's small fixture (6 identities, 4 of which reach `register`; 64-cell
/// reconstructions): a fifth of the default fixture's DAG time. The committed weights'
/// scores on it are recorded in `stages/reghead/weights/fixture.json` (`suite_gt_error`)
/// with these arguments.
const SMALL_FIXTURE: [&str; 3] = ["fixture.identities=6", "fixture.resolution=64", "fixture.image_size=64"];

/// The fixture and its DAG through `voxelize`, computed once for this file's tests.
fn prepared() -> &'static Path {
    static SHARED: OnceLock<PathBuf> = OnceLock::new();
    support::prepared(&SHARED, "register-fixture", |dir| {
        let mut a = args_in(dir, dir, &[]);
        a[1] = "stage=voxelize".into();
        run(&a);
    })
}

/// A fresh work folder holding a copy of the prepared cache.
fn work_dir() -> tempfile::TempDir {
    copy_of_cache(prepared())
}

fn args(work: &Path, extra: &[String]) -> Vec<String> {
    args_in(work, prepared(), extra)
}

/// `rhpipe run stage=register` with the cache under `work` and the fixture under `shared`.
fn args_in(work: &Path, shared: &Path, extra: &[String]) -> Vec<String> {
    let fixture = shared.join("fx");
    let mut a = vec![
        "run".to_string(),
        "stage=register".into(),
        format!("cache={}", work.join("cache").display()),
        format!("fixture.out={}", fixture.display()),
        format!("ingest.root={}", fixture.join("release").display()),
        format!("import.root={}", fixture.join("meshes").display()),
        format!("filter.annotations=[{}]", fixture.join("annotations.csv").display()),
        format!("register.ground_truth={}", fixture.join("ground_truth").display()),
    ];
    a.extend(SMALL_FIXTURE.iter().map(|s| s.to_string()));
    a.extend(extra.iter().cloned());
    a
}

/// Fewer anchors, queries and target samples than the defaults (3000 / 30000 / 60000) for the
/// scored optim runs: a fifth of the time, and optim still beats identity by the margins
/// asserted below.
const FAST: [&str; 3] = ["register.anchors=1000", "register.queries=10000", "register.target_samples=20000"];

/// Fewer still where only determinism, not quality, is checked.
const FASTER: [&str; 3] = ["register.anchors=500", "register.queries=5000", "register.target_samples=15000"];

/// `register.methods=[<methods>]` and the given budget.
fn methods_at(methods: &str, budget: &[&str]) -> Vec<String> {
    std::iter::once(format!("register.methods=[{methods}]")).chain(budget.iter().map(|s| s.to_string())).collect()
}

fn run(args: &[String]) -> String {
    rhpipe_ok(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn strings<'a>(b: &'a RecordBatch, name: &str) -> &'a StringArray {
    b.column_by_name(name).unwrap().as_any().downcast_ref::<StringArray>().unwrap()
}

/// (method -> mean of a gt column over rows where it is set).
fn mean_gt(batches: &[RecordBatch], column: &str) -> BTreeMap<String, f64> {
    let mut acc: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for b in batches {
        let methods = strings(b, "method");
        let values = b.column_by_name(column).unwrap().as_any().downcast_ref::<Float32Array>().unwrap();
        for i in 0..b.num_rows() {
            if values.is_valid(i) {
                let e = acc.entry(methods.value(i).to_string()).or_default();
                e.0 += f64::from(values.value(i));
                e.1 += 1;
            }
        }
    }
    acc.into_iter().map(|(m, (s, n))| (m, s / n as f64)).collect()
}

/// The batches without the measured wall-time columns (the only ones that may differ).
fn without_timing(batches: &[RecordBatch]) -> Vec<RecordBatch> {
    batches
        .iter()
        .map(|b| {
            let keep: Vec<usize> =
                (0..b.num_columns()).filter(|&i| !b.schema().field(i).name().contains("seconds")).collect();
            b.project(&keep).unwrap()
        })
        .collect()
}

#[test]
fn register_scores_methods_exports_and_blends() {
    let work = work_dir();
    let truth = prepared().join("fx/ground_truth");
    // An imported method: copies of the ground-truth meshes (another topology than the
    // reconstructions, and in the input frame), with one prediction missing.
    let predictions = work.path().join("predictions");
    copy_tree(&truth, &predictions);
    std::fs::remove_file(predictions.join("id000/frown.glb")).unwrap();
    let imported = format!("+register.imported.truthcopy='{}/{{identity}}/{{expression}}.glb'", predictions.display());
    let out =
        run(&args(work.path(), &[&[imported.clone()][..], &methods_at("identity,optim,truthcopy", &FAST)].concat()));
    assert!(
        out.contains("gt_error") && out.contains("optim"),
        "the stage summary prints the ground-truth table:\n{out}"
    );
    let cache = work.path().join("cache");
    let rows = read_output(&cache, "register", false);
    let align = read_output(&cache, "align", false);
    let neutral: BTreeMap<String, rhpipe_geometry::Mesh> = rhpipe_stages::align::AlignedMesh::read(&align)
        .unwrap()
        .iter()
        .filter(|r| r.expression == "open_m_open_e")
        .map(|r| (r.identity.to_string(), rhpipe_geometry::encode::decode(r.mesh).unwrap()))
        .collect();
    assert!(neutral.len() >= 3, "the fixture leaves several identities: {}", neutral.len());

    let mut per_method: BTreeMap<String, usize> = BTreeMap::new();
    for b in &rows {
        let (ids, exprs, methods) = (strings(b, "identity"), strings(b, "expression"), strings(b, "method"));
        let meshes = b.column_by_name("mesh").unwrap().as_any().downcast_ref::<BinaryArray>().unwrap();
        let corresponded = b.column_by_name("corresponded").unwrap().as_any().downcast_ref::<BooleanArray>().unwrap();
        for i in 0..b.num_rows() {
            *per_method.entry(methods.value(i).to_string()).or_default() += 1;
            let n = &neutral[ids.value(i)];
            match methods.value(i) {
                "identity" => {
                    assert_eq!(rhpipe_geometry::encode::decode(meshes.value(i)).unwrap().positions, n.positions)
                }
                "optim" => {
                    let m = rhpipe_geometry::encode::decode(meshes.value(i)).unwrap();
                    assert!(corresponded.value(i) && m.triangles == n.triangles);
                    if exprs.value(i) == "open_m_open_e" {
                        assert_eq!(m.positions, n.positions, "identity transforms leave the neutral exactly");
                    }
                }
                _ => {
                    assert!(!corresponded.value(i), "the truth's topology is not the reconstruction's");
                    let problem = strings(b, "problem");
                    let missing = ids.value(i) == "id000" && exprs.value(i) == "frown";
                    assert_eq!(problem.is_valid(i), missing, "only the deleted prediction is a problem");
                    if missing {
                        assert!(
                            problem.value(i).contains("no prediction at") && meshes.is_null(i),
                            "{}",
                            problem.value(i)
                        );
                    }
                }
            }
        }
    }
    let n_items = neutral.len() * 10;
    assert_eq!(
        per_method,
        BTreeMap::from([("identity".into(), n_items), ("optim".into(), n_items), ("truthcopy".into(), n_items)])
    );

    // A corresponded method written as OBJ (the neutral's `v` order, its faces regrouped as
    // exporters do by material: in reverse order, each from its second corner): every row
    // is corresponded and scores exactly like `identity`, whose meshes it copies.
    let obj_predictions = work.path().join("obj_predictions");
    for (identity, mesh) in &neutral {
        std::fs::create_dir_all(obj_predictions.join(identity)).unwrap();
        let regrouped: Vec<[u32; 3]> = mesh.triangles.iter().rev().map(|&[a, b, c]| [b, c, a]).collect();
        for e in &rhpipe_stages::release::vocabulary().expressions {
            let plain = rhpipe_geometry::Mesh {
                positions: mesh.positions.clone(),
                triangles: regrouped.clone(),
                ..Default::default()
            };
            rhpipe_geometry::obj::write_obj(&plain, &obj_predictions.join(identity).join(format!("{e}.obj"))).unwrap();
        }
    }
    let objcopy = format!("+register.imported.objcopy='{}/{{identity}}/{{expression}}.obj'", obj_predictions.display());
    run(&args(work.path(), &[objcopy, "register.methods=[identity,objcopy]".into()]));
    let obj_rows = read_output(&cache, "register", false);
    for b in &obj_rows {
        let corresponded = b.column_by_name("corresponded").unwrap().as_any().downcast_ref::<BooleanArray>().unwrap();
        for i in 0..b.num_rows() {
            assert!(
                corresponded.value(i),
                "{} {} {}",
                strings(b, "method").value(i),
                strings(b, "identity").value(i),
                strings(b, "expression").value(i)
            );
        }
    }
    let obj_gt = mean_gt(&obj_rows, "gt_error");
    assert_eq!(obj_gt["objcopy"], obj_gt["identity"], "{obj_gt:?}");

    // optim beats identity: clearly where the jaw closes the mouth, and overall (measured at
    // FAST on this fixture: 74% and 85% of identity's). (Not asserted for the eyes: the lids
    // slide over eyeballs that stay, so half the eye region's vertices are right where
    // `identity` leaves them; BENCHMARKS.md.)
    let (all, mouth) = (mean_gt(&rows, "gt_error"), mean_gt(&rows, "gt_error_mouth"));
    assert!(mouth["optim"] < 0.8 * mouth["identity"], "mouth error: {mouth:?}");
    assert!(all["optim"] < 0.9 * all["identity"], "overall error: {all:?}");
    assert!(!all.contains_key("truthcopy"), "no per-vertex error without correspondence");

    // Export: one GLB per identity, valid for the Khronos validator.
    let export_dir = work.path().join("export");
    let mut export =
        args(work.path(), &[&[imported.clone()][..], &methods_at("identity,optim,truthcopy", &FAST)].concat());
    export[0] = "export".into();
    export.extend(["method=optim".to_string(), format!("out={}", export_dir.display())]);
    let listing = run(&export);
    assert_eq!(listing.lines().count(), neutral.len(), "{listing}");
    let first = export_dir.join(format!("{}.glb", neutral.keys().next().unwrap()));
    let node =
        std::process::Command::new("node").arg(repo_root().join("scripts/validate_gltf.js")).arg(&first).output();
    match node {
        Ok(o) => assert!(
            o.status.success(),
            "validator: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        ),
        Err(e) => panic!("node is needed for the glTF validator (scripts/setup.sh installs it): {e}"),
    }
    let doc = gltf::Gltf::open(&first).unwrap();
    let mesh = doc.meshes().next().unwrap();
    let names: Vec<String> = mesh
        .extras()
        .as_ref()
        .map(|r| {
            serde_json::from_str::<serde_json::Value>(r.get()).unwrap()["targetNames"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_str().unwrap().to_string())
                .collect()
        })
        .unwrap();
    assert_eq!(names.len(), 9);
    assert!(names.contains(&"frown".to_string()) && !names.contains(&"open_m_open_e".to_string()));

    reghead_committed_trained_and_held_out(work.path(), &neutral);
}

/// The tiny `train` run's four losses below, recorded at 83b2589 (every identity held in
/// memory), on this file's fixture.
const RECORDED_TINY_LOSSES: [f64; 4] =
    [0.0834000464528799, 0.11750456318259239, 0.09952080994844437, 0.12396762520074844];

/// A float64 column's values.
fn floats(b: &RecordBatch, name: &str) -> Vec<Option<f64>> {
    let column = b.column_by_name(name).unwrap().as_any().downcast_ref::<Float64Array>().unwrap();
    column.iter().collect()
}

/// The learned method on the same fixture DAG: the committed weights load into the current
/// architecture and give the scores recorded beside them; a tiny `train` run writes
/// weights that `reghead` uses; the report leaves the identities they were trained on out.
fn reghead_committed_trained_and_held_out(work: &Path, neutral: &BTreeMap<String, rhpipe_geometry::Mesh>) {
    let cache = work.join("cache");
    let recorded: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo_root().join("stages/reghead/weights/fixture.json")).unwrap(),
    )
    .unwrap();
    let weights = format!(
        "register.reghead.weights={}",
        repo_root().join("stages/reghead/weights/fixture.safetensors").display()
    );
    let suite = &recorded["suite_gt_error"];
    assert_eq!(suite["fixture"].as_str(), Some(SMALL_FIXTURE.join(" ").as_str()), "recorded on this file's fixture");
    run(&args(work, &["register.methods=[identity,reghead]".into(), weights]));
    let rows = read_output(&cache, "register", false);
    let measured: Vec<(f64, f64)> = [("gt_error", "overall"), ("gt_error_eye", "eye"), ("gt_error_mouth", "mouth")]
        .map(|(column, key)| (mean_gt(&rows, column)["reghead"], suite[key].as_f64().unwrap()))
        .to_vec();
    // libtorch's CPU kernels differ by instruction set, and their rounding moves the coarse
    // anchors by ulps, enough to send some stencil slots to a neighbouring voxel: on an AVX2
    // EPYC the demo's means were 0.16%, 0.08%, 0.55% from the recording machine's. A network
    // not loaded as trained (untrained, `identity`: +74%) or another function is far outside.
    let close = measured.iter().all(|(got, want)| (got - want).abs() <= 0.01 * want);
    assert!(close, "reghead's (overall, eye, mouth) GT errors (measured, recorded): {measured:?}");

    // A few training steps on the fixture, id000 held out.
    let train_dir = work.join("train");
    let published = work.join("weights.safetensors");
    let tiny = [
        "train.steps=4",
        "train.checkpoint_every=2",
        "train.anchors=200",
        "train.queries=1000",
        "train.target_points=1000",
        "train.views=1",
        "train.image_size=32",
        "train.model.global_tokens=128",
        "train.test_fraction=0",
        "train.held_out=[id000]",
    ];
    let mut train_args = args(
        work,
        &[
            format!("train.work_dir={}", train_dir.display()),
            format!("train.publish={}", published.display()),
            // The learning curve on id000, the one held out, at steps 2 and 4.
            "train.validation.every=2".into(),
            format!("train.validation.ground_truth={}", prepared().join("fx/ground_truth").display()),
        ],
    );
    train_args.retain(|a| a != "stage=register");
    train_args.push("stage=train".into());
    train_args.extend(tiny.iter().map(|s| s.to_string()));
    let out = run(&train_args);
    assert!(out.contains("4 steps, final loss") && out.contains("use register.reghead.weights="), "{out}");
    let steps = read_output(&cache, "train", false);
    assert_eq!(steps.iter().map(|b| b.num_rows()).sum::<usize>(), 4);
    // The steps' losses are those of the trainer that held every identity in memory
    // (recorded at 83b2589): reading each step's identity from the cache changes nothing.
    // libtorch's per-instruction-set kernels (as above): an AVX-512 EPYC was 0.019-0.22% off,
    // bit for bit the build before the fused splats (21a509d) there.
    let losses: Vec<f64> = steps.iter().flat_map(|b| floats(b, "loss")).map(Option::unwrap).collect();
    for (got, want) in losses.iter().zip(RECORDED_TINY_LOSSES) {
        assert!((got - want).abs() <= 5e-3 * want, "{losses:?} vs {RECORDED_TINY_LOSSES:?}");
    }
    // The learning curve: scored at steps 2 and 4 only, every score there.
    let psnr: Vec<Option<f64>> = steps.iter().flat_map(|b| floats(b, "validation_psnr")).collect();
    let gt: Vec<Option<f64>> = steps.iter().flat_map(|b| floats(b, "validation_gt_error")).collect();
    assert!(psnr[0].is_none() && psnr[2].is_none() && gt[1].is_some() && gt[3].is_some(), "{psnr:?} {gt:?}");
    assert!(
        psnr[3].is_some_and(|p| p > 10.0 && p < 60.0) && gt[3].is_some_and(|g| g > 0.0 && g < 0.1),
        "{psnr:?} {gt:?}"
    );
    assert!(out.contains("held-out at step 4: GT error"), "{out}");
    assert_eq!(std::fs::read_to_string(published.with_extension("validation.csv")).unwrap().lines().count(), 3);
    let curve = image::open(published.with_extension("validation.png")).unwrap();
    assert_eq!((curve.width(), curve.height()), (720, 680));
    let plot = image::open(published.with_extension("loss.png")).unwrap();
    assert_eq!((plot.width(), plot.height()), (720, 400));
    // Each plot is titled: black text in the band above its first panel.
    for image in [&curve, &plot] {
        let title = image.to_rgb8();
        let inked = (0..image.width()).flat_map(|x| (0..20).map(move |y| (x, y)));
        assert!(inked.filter(|&(x, y)| title.get_pixel(x, y).0 == [0, 0, 0]).count() > 100);
    }
    assert_eq!(std::fs::read_to_string(published.with_extension("loss.csv")).unwrap().lines().count(), 5);
    let meta = rhpipe_reghead::read_meta(&published).unwrap();
    assert_eq!(meta.step, 4);
    assert!(
        !meta.training_identities.contains(&"id000".to_string()) && meta.training_identities.len() == neutral.len() - 1,
        "{:?}",
        meta.training_identities
    );
    assert!(std::fs::read_dir(&train_dir)
        .unwrap()
        .flatten()
        .any(|d| d.path().join("checkpoint.safetensors").is_file()));

    // Scored with those weights, the report keeps only id000.
    let scored = [
        format!("register.reghead.weights={}", published.display()),
        "register.methods=[identity,reghead]".into(),
        "evaluate.image_size=64".into(),
    ];
    let mut report_args = args(work, &scored);
    report_args.retain(|a| a != "stage=register");
    report_args.extend(["stage=report".to_string(), format!("report.out={}", work.join("report").display())]);
    run(&report_args);
    let trained_on: Vec<(String, bool)> = read_output(&cache, "register", false)
        .iter()
        .flat_map(|b| {
            let flags =
                b.column_by_name("trained_on").unwrap().as_any().downcast_ref::<BooleanArray>().unwrap().clone();
            let (ids, methods) = (strings(b, "identity").clone(), strings(b, "method").clone());
            (0..b.num_rows())
                .filter(move |&i| methods.value(i) == "reghead")
                .map(move |i| (ids.value(i).to_string(), flags.value(i)))
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(trained_on.iter().all(|(id, t)| *t == (id != "id000")), "{trained_on:?}");
    let table = std::fs::read_to_string(work.join("report/ground_truth.md")).unwrap();
    assert!(table.contains("Held-out identities only") && table.contains("reghead"), "{table}");
    let per_identity = std::fs::read_dir(work.join("report/sheets"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect::<Vec<_>>();
    assert_eq!(per_identity, vec!["id000.png".to_string()], "only the held-out identity is shown");

    // register.held_out_only: every method registers id000 alone; `reghead_fit` refines the
    // (4-step, worse than no motion) network's prediction towards the surface: closer to the
    // truth than either.
    // (At the tiny network's K = 200: `reghead_fit` would refine at `optim`'s 3000.)
    let with_fit = [
        "register.methods=[identity,reghead,reghead_fit]".into(),
        "register.held_out_only=true".into(),
        "register.reghead.anchors=200".into(),
    ];
    run(&[args(work, &scored), with_fit.to_vec()].concat());
    let registered: Vec<(String, String)> = read_output(&cache, "register", false)
        .iter()
        .flat_map(|b| {
            (0..b.num_rows())
                .map(|i| (strings(b, "identity").value(i).to_string(), strings(b, "method").value(i).to_string()))
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(!registered.is_empty() && registered.iter().all(|(id, _)| id == "id000"), "{registered:?}");
    assert!(
        ["identity", "reghead", "reghead_fit"].iter().all(|m| registered.iter().any(|(_, method)| method == m)),
        "{registered:?}"
    );
    let errors = mean_gt(&read_output(&cache, "register", false), "gt_error");
    // (Measured: identity 0.0147, reghead 0.0150, reghead_fit 0.0142.)
    assert!(errors["reghead_fit"] < errors["reghead"].min(errors["identity"]), "{errors:?}");
}

#[test]
fn anchor_draws_agree_and_threads_do_not_change_the_output() {
    let work = work_dir();
    let fast = methods_at("optim", &FASTER);
    let run_with = |extra: &[&str]| -> Vec<RecordBatch> {
        let mut a: Vec<String> = fast.to_vec();
        a.extend(extra.iter().map(|s| s.to_string()));
        run(&args(work.path(), &a));
        read_output(&work.path().join("cache"), "register", false)
    };
    let seed4 = run_with(&["threads=2"]);
    let seed4_one_thread = run_with(&["threads=1", "force=true"]);
    assert_eq!(without_timing(&seed4), without_timing(&seed4_one_thread), "1 and 2 threads give the same rows");
    let seed0 = run_with(&["register.anchor_seed=0"]);
    let (a, b) = (mean_gt(&seed4, "gt_error")["optim"], mean_gt(&seed0, "gt_error")["optim"]);
    assert!((a - b).abs() < 0.05 * a, "another anchor draw changes the error by < 5%: {a} vs {b}");
    assert_ne!(without_timing(&seed4), without_timing(&seed0), "the draw does change the anchors");
    // The ablation's fixed layout does not depend on the seed.
    let anchors = |batches: &[RecordBatch]| {
        batches.iter().map(|b| b.column_by_name("anchors").unwrap().clone()).collect::<Vec<_>>()
    };
    let fixed4 = run_with(&["register.fixed_anchors=true"]);
    let fixed0 = run_with(&["register.fixed_anchors=true", "register.anchor_seed=0"]);
    assert_eq!(anchors(&fixed4), anchors(&fixed0));
    assert_ne!(anchors(&fixed4), anchors(&seed4));
}

#[test]
fn blend_renders_the_blended_mesh() {
    let work = work_dir();
    let fast = methods_at("optim", &FASTER);
    run(&args(work.path(), &fast));
    let rows = read_output(&work.path().join("cache"), "register", false);
    let identity = strings(&rows[0], "identity").value(0).to_string();
    let png = work.path().join("blend.png");
    let mut a = args(work.path(), &fast);
    a[0] = "blend".into();
    a[1] = format!("identity={identity}");
    a.push("weights=frown:0.7,close_m_close_e:1".into());
    a.push(format!("out={}", png.display()));
    let printed = run(&a);
    assert!(printed.contains("blend.png"));
    let image = image::open(&png).unwrap().to_rgb8();
    assert_eq!(image.dimensions(), (512, 512));
    assert!(image.pixels().any(|p| p.0 != [255, 255, 255]), "the head is in the picture");
    a.retain(|s| !s.starts_with("weights="));
    a.push("weights=no_such_shape:1".into());
    let out = rhpipe(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!out.status.success() && stderr(&out).contains("no blendshape `no_such_shape`"), "{}", stderr(&out));
}

#[test]
fn bench_register_runs_the_stage_per_anchor_method() {
    let work = work_dir();
    let bench_args = |methods: &str| {
        let mut a = args(work.path(), &methods_at(methods, &FASTER));
        a[0] = "bench".into();
        a[1] = "register".into();
        a
    };
    let printed = run(&bench_args("identity,optim"));
    let rows: Vec<&str> = printed.lines().filter(|l| l.split_whitespace().nth(1) == Some("optim")).collect();
    // 4 of the fixture's identities reach `register`, each with 9 targets; then the summary row.
    assert_eq!(rows.len(), 4, "{printed}");
    assert!(rows.iter().all(|l| l.split_whitespace().nth(2) == Some("9")), "{printed}");
    let summary = printed.lines().find(|l| l.starts_with("optim ")).unwrap_or_else(|| panic!("{printed}"));
    assert_eq!(summary.split_whitespace().nth(1), Some("4"), "{printed}");
    let second_words: Vec<&str> = printed.lines().filter_map(|l| l.split_whitespace().nth(1)).collect();
    assert!(!second_words.contains(&"identity"), "`identity` is not an anchor method: {printed}");
    let out = rhpipe(&bench_args("identity").iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!out.status.success() && stderr(&out).contains("names no anchor method"), "{}", stderr(&out));
}
