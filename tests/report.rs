//! `evaluate` + `report` on the fixture: the README's run goes to the report and prints it,
//! the files are bit-identical for 1 and 4 shards and on re-runs, every link of
//! `index.html` resolves, and mixed protocols are refused.

mod support;

use rhpipe_engine::arrow::array::{Array, ArrayRef, Float64Array, StringArray};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use support::*;

fn args(work: &Path, cache: &str, out: &str, extra: &[&str]) -> Vec<String> {
    let fixture = work.join("fx");
    let mut a = vec![
        "run".to_string(),
        format!("cache={}", work.join(cache).display()),
        format!("fixture.out={}", fixture.display()),
        // A small fixture (the default's 8 heads at 128³ are the demo's): the report's files,
        // not registration quality, are under test.
        "fixture.identities=5".into(),
        "fixture.resolution=48".into(),
        "fixture.image_size=64".into(),
        "segment.image_size=160".into(),
        format!("ingest.root={}", fixture.join("release").display()),
        format!("import.root={}", fixture.join("meshes").display()),
        format!("filter.annotations=[{}]", fixture.join("annotations.csv").display()),
        format!("register.ground_truth={}", fixture.join("ground_truth").display()),
        format!("report.out={}", work.join(out).display()),
        // Small optim settings, for the same reason.
        "register.anchors=500".into(),
        "register.queries=5000".into(),
        "register.target_samples=15000".into(),
        "evaluate.image_size=128".into(),
        "report.runtime=false".into(),
    ];
    // The manifest's real LPIPS weights only where a run names weights: the report's
    // other checks include what a table says when LPIPS is missing.
    if !extra.iter().any(|e| e.starts_with("evaluate.lpips_weights=")) {
        a.push("evaluate.lpips_weights=null".into());
    }
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    walkdir::WalkDir::new(dir)
        .into_iter()
        .flatten()
        .filter(|e| e.file_type().is_file())
        .map(|e| (e.path().strip_prefix(dir).unwrap().display().to_string(), std::fs::read(e.path()).unwrap()))
        .collect()
}

#[test]
fn the_report_is_complete_reproducible_and_linked() {
    let work = tempfile::tempdir().unwrap();
    let run = |a: Vec<String>| rhpipe_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let out = run(args(work.path(), "cache1", "report1", &["shards=1"]));
    let index = work.path().join("report1/index.html");
    assert!(out.contains(&index.display().to_string()), "the run prints where index.html is:\n{out}");
    assert!(
        out.contains("| Method | PSNR ↑ | SSIM ↑ | LPIPS ↓ | CD ↓ | D-Err. ↓ | N-Cons. ↑ | Sil. IoU ↑ |"),
        "and Table 1:\n{out}"
    );
    let first = files(&work.path().join("report1"));
    for name in [
        "table1.md",
        "table1.csv",
        "table1.tex",
        "per_expression.md",
        "local_amplitude.md",
        "local_amplitude.csv",
        "ground_truth.md",
        "index.html",
    ] {
        assert!(first.contains_key(name), "{name} missing: {:?}", first.keys().collect::<Vec<_>>());
    }
    // Local amplitude: every row of the paper's Table 5, the open mouth (the registration
    // neutral) included, with depth, RGB and composite columns; the open mouth is not a
    // Table 1 / per-expression item.
    let amplitude = String::from_utf8(first["local_amplitude.md"].clone()).unwrap();
    for row in ["| eye | close_m_close_e |", "| mouth | open_m_open_e |", "| mouth | halfo_m_o_e |"] {
        assert!(amplitude.contains(row), "{row} missing:\n{amplitude}");
    }
    assert!(
        amplitude.contains("optim depth %")
            && amplitude.contains("optim RGB %")
            && amplitude.contains("optim composite %"),
        "{amplitude}"
    );
    assert!(
        !String::from_utf8_lossy(&first["per_expression.md"]).contains("open_m_open_e"),
        "the neutral is not scored"
    );
    // A_target comes from the ground-truth pair alone: the same for every method of a row.
    let cache = work.path().join("cache1");
    let evaluated = read_output(&cache, "evaluate", false);
    let mut targets: BTreeMap<(String, String), Vec<Option<f64>>> = BTreeMap::new();
    for b in &evaluated {
        let col = |name: &str| b.column_by_name(name).unwrap().as_any().downcast_ref::<StringArray>().unwrap().clone();
        let (ids, exprs, views) = (col("identity"), col("expression"), col("view"));
        let mouth = b.column_by_name("mouth_target_depth").unwrap().as_any().downcast_ref::<Float64Array>().unwrap();
        for i in 0..b.num_rows() {
            if views.value(i) == "mean" {
                targets
                    .entry((ids.value(i).to_string(), exprs.value(i).to_string()))
                    .or_default()
                    .push(mouth.is_valid(i).then(|| mouth.value(i)));
            }
        }
    }
    assert!(targets.keys().any(|(_, e)| e == "open_m_open_e"), "the neutral's amplitude rows are there");
    for (key, values) in &targets {
        assert!(values.len() == 2 && values.windows(2).all(|w| w[0] == w[1]), "{key:?}: {values:?}");
    }
    let table1 = String::from_utf8(first["table1.md"].clone()).unwrap();
    assert!(table1.contains("LPIPS missing: no LPIPS weights configured"), "the missing LPIPS says why:\n{table1}");
    assert!(table1.contains("| optim |") && table1.contains("| identity |"));
    assert!(
        String::from_utf8_lossy(&first["table1.tex"]).contains("\\toprule")
            && String::from_utf8_lossy(&first["table1.tex"]).contains("\\textbf{")
    );

    // Every link and image of index.html resolves (what a browser would fetch), but the
    // viewer's, which `rhpipe view` writes beside the report.
    let html = String::from_utf8(first["index.html"].clone()).unwrap();
    assert!(html.contains("<a href=\"viewer/index.html\">"), "the report links the viewer");
    let mut links = 0;
    for attr in ["href=\"", "src=\""] {
        for part in html.split(attr).skip(1) {
            let target = part.split('"').next().unwrap();
            if target == "viewer/index.html" {
                continue;
            }
            assert!(first.contains_key(target), "index.html links {target}, which is not in the report");
            links += 1;
        }
    }
    assert!(links > 10 && html.contains("<img src=\"sheets/"), "{links} links");

    // Headless Chromium loads index.html with every image; a missing sheet shows as broken.
    let browse = |dir: &Path| -> String {
        std::fs::copy(repo_root().join("tests/data/check_report.html"), dir.join("check.html")).unwrap();
        let out = std::process::Command::new("chromium")
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--allow-file-access-from-files",
                "--virtual-time-budget=10000",
                "--dump-dom",
            ])
            .arg(format!("file://{}", dir.join("check.html").display()))
            .output()
            .expect("headless chromium (scripts/setup.sh installs Debian's chromium)");
        let dom = String::from_utf8_lossy(&out.stdout).into_owned();
        dom.split("<pre id=\"result\">").nth(1).and_then(|r| r.split('<').next()).unwrap_or_default().to_string()
    };
    let copy = work.path().join("browse");
    for (name, bytes) in &first {
        std::fs::create_dir_all(copy.join(name).parent().unwrap()).unwrap();
        std::fs::write(copy.join(name), bytes).unwrap();
    }
    let loaded = browse(&copy);
    assert!(
        loaded.starts_with(&format!("images={} broken=0", first.keys().filter(|k| k.starts_with("sheets/")).count()))
            && loaded.contains("tables=4"),
        "{loaded}"
    );
    let sheet = first.keys().find(|k| k.starts_with("sheets/")).unwrap().clone();
    std::fs::remove_file(copy.join(&sheet)).unwrap();
    assert!(browse(&copy).contains(&format!("broken=1 {sheet}")), "the check sees a broken image");

    // A re-run changes no byte (and restores a deleted file from the cache).
    std::fs::remove_file(work.path().join("report1/table1.md")).unwrap();
    run(args(work.path(), "cache1", "report1", &["shards=1"]));
    assert_eq!(files(&work.path().join("report1")), first);

    // 4 shards from scratch: the same bytes.
    run(args(work.path(), "cache4", "report4", &["shards=4"]));
    assert_eq!(files(&work.path().join("report4")), first, "1 shard and 4 shards give the same report");

    // Results under different protocols are refused, naming the field.
    let evaluate = read_output(&work.path().join("cache1"), "evaluate", false);
    let mut changed: Vec<RecordBatch> = evaluate.clone();
    let b = &changed[0];
    let index = b.schema().index_of("protocol").unwrap();
    let protocols = b.column(index).as_any().downcast_ref::<StringArray>().unwrap();
    let other: StringArray = (0..b.num_rows())
        .map(|i| {
            Some(if i == 0 {
                protocols.value(i).replace("\"resolution\":128", "\"resolution\":512")
            } else {
                protocols.value(i).to_string()
            })
        })
        .collect();
    let mut columns: Vec<ArrayRef> = b.columns().to_vec();
    columns[index] = Arc::new(other);
    changed[0] = RecordBatch::try_new(b.schema(), columns).unwrap();
    let error = rhpipe_stages::report::build(&changed, &[], &rhpipe_stages::report::ReportConfig::default())
        .expect_err("mixed protocols are refused")
        .to_string();
    assert!(error.contains("`resolution`") && error.contains("128") && error.contains("512"), "{error}");

    // `report.sheets` bounds the contact sheets (the first identities), and says so.
    let capped = rhpipe_stages::report::build(
        &evaluate,
        &[],
        &rhpipe_stages::report::ReportConfig { sheets: 1, ..Default::default() },
    )
    .unwrap();
    let sheets: Vec<&str> = capped.iter().map(|(p, _)| p.as_str()).filter(|p| p.starts_with("sheets/")).collect();
    let all: Vec<&String> = first.keys().filter(|k| k.starts_with("sheets/")).collect();
    assert!(all.len() > 1 && sheets == [all[0].as_str()], "{sheets:?} of {all:?}");
    let html = String::from_utf8(capped.iter().find(|(p, _)| p == "index.html").unwrap().1.clone()).unwrap();
    assert!(
        html.contains(&format!("Sheets of the first 1 of the {} identities (`report.sheets`).", all.len()))
            && html.matches("<img src=\"sheets/").count() == 1,
        "{html}"
    );

    // With LPIPS weights (the parity fixture), the column has numbers and the note is gone.
    let weights = repo_root().join("tests/golden/lpips_alex_rand_seed0.safetensors");
    let lpips_weights = format!("evaluate.lpips_weights={}", weights.display());
    run(args(work.path(), "cache1", "lpips", &["shards=1", &lpips_weights]));
    let table1 = std::fs::read_to_string(work.path().join("lpips/table1.md")).unwrap();
    assert!(
        !table1.contains("LPIPS missing") && !table1.lines().any(|l| l.starts_with("| optim |") && l.contains("—")),
        "{table1}"
    );

    // A sweep: two variants, side by side (the default's 3 fine iterations: cached);
    // variants under different protocols are refused.
    let mut sweep = args(work.path(), "cache1", "sweep", &["shards=1", "register.optim.fine_iterations=2,3"]);
    sweep.insert(1, "-m".into());
    let printed = run(sweep);
    let ablation = std::fs::read_to_string(work.path().join("sweep/ablation.md")).unwrap();
    assert!(
        printed.contains("ablation.md")
            && ablation.contains("| register.optim.fine_iterations=2 | optim |")
            && ablation.contains("| register.optim.fine_iterations=3 | optim |"),
        "{ablation}"
    );
    assert!(work.path().join("sweep/variants/register.optim.fine_iterations=3/index.html").is_file());
    let mut mixed = args(work.path(), "cache1", "mixed", &["shards=1", "evaluate.image_size=64,128"]);
    mixed.insert(1, "-m".into());
    let refused = rhpipe(&mixed.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!refused.status.success() && stderr(&refused).contains("`resolution`"), "{}", stderr(&refused));
}

/// `scripts/ablation_seeds.py` on a seed-replicated sweep's folders (what `rhpipe run -m
/// sweep=... train.seed=1,2,3` writes): each variant's mean ± sample sd, in the sweep's order.
#[test]
fn seed_replicates_collapse_to_their_mean_and_standard_deviation() {
    let out = tempfile::tempdir().unwrap();
    let table1 = "Method,PSNR ↑,SSIM ↑,LPIPS ↓,CD ↓,D-Err. ↓,N-Cons. ↑,Sil. IoU ↑,Time ↓\n";
    for (variant, psnr) in [("knn", [21.0, 22.0, 26.0]), ("full", [24.0, 24.0, 24.0])] {
        for (seed, p) in (1..).zip(psnr) {
            let folder = out.path().join("variants").join(format!("{variant}_train.seed={seed}"));
            std::fs::create_dir_all(&folder).unwrap();
            let row = format!("reghead,{p},0.95,,0.005,0.004,0.98,0.99,0.2 s\n");
            std::fs::write(folder.join("table1.csv"), format!("{table1}optim,1,1,,1,1,1,1,1 s\n{row}")).unwrap();
            let gt = format!("Method,Overall ↓,Eye ↓,Mouth ↓\nreghead,0.00{seed},0.01,0.02\n");
            std::fs::write(folder.join("ground_truth.csv"), gt).unwrap();
        }
    }
    std::fs::write(
        out.path().join("ablation.csv"),
        "Variant,Method\nfull train.seed=1,reghead\nknn train.seed=1,reghead\n",
    )
    .unwrap();
    let script = repo_root().join("scripts/ablation_seeds.py");
    let status = std::process::Command::new("python3").arg(script).arg(out.path()).output().unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let md = std::fs::read_to_string(out.path().join("ablation_seeds.md")).unwrap();
    let rows: Vec<&str> = md.lines().skip(2).collect();
    // The sweep's order (full first), not the folders' (knn first); knn's PSNR: mean 23,
    // sample sd sqrt(((−2)² + (−1)² + 3²) / 2) = 2.65; GT 0.001, 0.002, 0.003: 0.002 ± 0.001.
    assert!(rows[0].starts_with("| full | 1,2,3 | 0.00200 ± 0.00100 |"), "{md}");
    assert!(rows[0].contains("| 24.00 ± 0.00 |") && rows[1].contains("| 23.00 ± 2.65 |"), "{md}");
    // An empty column (no LPIPS) stays empty.
    assert!(rows[1].contains("| — |"), "{md}");
}
