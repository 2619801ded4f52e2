//! `rhpipe view` in a real browser: headless Chromium (WebGL on SwiftShader) driven by
//! `viewer/browser/drive.js` (puppeteer-core) loads the served site of a small DAG — an
//! imported method whose expressions move labelled regions, `identity`, the fixture's ground
//! truth, a retargeted animation — and reports what it sees; this test decides if it is right.

mod support;

use rhpipe_geometry::Mesh;
use rhpipe_stages::segment::REGIONS;
use std::io::BufRead;
use std::path::Path;
use support::*;

fn region(name: &str) -> u8 {
    REGIONS.iter().find(|r| r.0 == name).map(|r| r.1).expect("a segmentation region")
}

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
        format!("register.ground_truth={}", fixture.join("ground_truth").display()),
        format!("+register.imported.moved='{}/{{identity}}/{{expression}}.glb'", work.join("moved").display()),
        "register.methods=[moved,identity]".into(),
    ]
}

fn rhpipe_in(command: &str, work: &Path, extra: &[String]) -> String {
    let mut args = vec![command.to_string()];
    args.extend(dag(work));
    args.extend(extra.iter().cloned());
    rhpipe_ok(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// The canonical neutral with labels by height (top band: eye, bottom band: mouth) and,
/// per expression, only its region moved: brows and eye closures move the eye band, mouth
/// expressions the mouth band (a closed-mouth eye closure moves both, as the vocabulary's do).
fn regions_moved(expression: &str, neutral: &Mesh) -> Mesh {
    let (lo, hi) = neutral.bounds();
    let height = hi[1] - lo[1];
    let at = |p: &[f32; 3]| (p[1] - lo[1]) / height;
    let labels: Vec<u8> = neutral
        .positions
        .iter()
        .map(|p| match at(p) {
            h if (0.55..0.8).contains(&h) => region("eye"),
            h if h < 0.3 => region("mouth"),
            _ => 0,
        })
        .collect();
    let (eye, mouth) = match expression {
        "raise_eyebrows" => (0.04, 0.0),
        "frown" => (-0.03, 0.0),
        "halfo_m_o_e" => (0.0, -0.04),
        "close_m_smile" => (0.0, 0.05),
        e if e.starts_with("close_m_") => (-0.02, 0.03),
        _ => (0.0, 0.0),
    };
    let positions = neutral
        .positions
        .iter()
        .zip(&labels)
        .map(|(p, &label)| {
            let shift = if label == region("eye") {
                eye
            } else if label == region("mouth") {
                mouth
            } else {
                0.0
            };
            [p[0], p[1] + shift * height, p[2]]
        })
        .collect();
    let mut mesh = neutral.with_positions(positions);
    mesh.vertex_labels = Some(labels);
    mesh
}

/// The aligned neutrals (canonical frame, where the viewer's camera looks) edited into an
/// imported method.
fn write_moved_method(cache: &Path, out: &Path) {
    let vocabulary = rhpipe_stages::release::vocabulary();
    let batches = read_output(cache, "align", false);
    for row in rhpipe_stages::align::AlignedMesh::read(&batches).unwrap() {
        if row.expression != vocabulary.neutral {
            continue;
        }
        let neutral = rhpipe_geometry::encode::decode(row.mesh).unwrap();
        std::fs::create_dir_all(out.join(row.identity)).unwrap();
        for expression in &vocabulary.expressions {
            let path = out.join(row.identity).join(format!("{expression}.glb"));
            rhpipe_geometry::gltf_io::write_glb(&regions_moved(expression, &neutral), &path).unwrap();
        }
    }
}

/// `rhpipe view serve=true port=0` in the background, and the URL it prints.
struct Server(std::process::Child, String);

impl Server {
    fn start(work: &Path, extra: &[String]) -> Server {
        let mut args = vec!["view".to_string()];
        args.extend(dag(work));
        args.extend(extra.iter().cloned());
        args.extend(["serve=true".into(), "port=0".into()]);
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rhpipe"))
            .args(&args)
            .current_dir(repo_root())
            .env("NO_COLOR", "1")
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
        for line in lines {
            let line = line.unwrap();
            if let Some(url) = line.strip_prefix("viewer: http://") {
                let url = format!("http://{}", url.split_whitespace().next().unwrap());
                return Server(child, url);
            }
        }
        panic!("rhpipe view printed no URL: {:?}", child.wait());
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn drive(args: &[&str]) -> String {
    let out = std::process::Command::new("node")
        .arg(repo_root().join("viewer/browser/drive.js"))
        .args(args)
        .output()
        .expect("node (scripts/setup.sh installs it with puppeteer-core and chromium)");
    assert!(out.status.success(), "drive.js {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn floats(value: &serde_json::Value) -> Vec<f64> {
    value.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect()
}

#[test]
fn the_viewer_shows_what_rhpipe_computes_in_a_real_browser() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    rhpipe_in("run", w, &["stage=align".into()]);
    write_moved_method(&w.join("cache"), &w.join("moved"));
    rhpipe_in("run", w, &["stage=register".into()]);
    let vocabulary = rhpipe_stages::release::vocabulary();
    let targets: Vec<String> = vocabulary.expressions.iter().filter(|e| **e != vocabulary.neutral).cloned().collect();

    // An animation to play: the synthetic take on one identity.
    let take = w.join("take.csv");
    rhpipe_ok(&["retarget-take", &format!("out={}", take.display())]);
    let animations = w.join("animations");
    rhpipe_in(
        "retarget",
        w,
        &[
            "method=moved".into(),
            "identity=all".into(),
            format!("input={}", take.display()),
            "frames=2".into(),
            "size=64".into(),
            format!("out={}", animations.display()),
        ],
    );

    let site = w.join("site");
    let server = Server::start(w, &[format!("out={}", site.display()), format!("animations={}", animations.display())]);
    let url = format!("{}?identity=", server.1);
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(site.join("manifest.json")).unwrap()).unwrap();
    let identity = manifest["identities"][0]["id"].as_str().unwrap().to_string();
    assert_eq!(manifest["methods"], serde_json::json!(["moved", "identity", "ground_truth"]));

    let weights = serde_json::json!({"raise_eyebrows": 0.7, "halfo_m_o_e": 0.4, "close_m_close_e": 0.25});
    let plan = serde_json::json!({
        "method": "moved",
        "regions": {"eye": region("eye"), "mouth": region("mouth")},
        "moves": {"raise_eyebrows": "eye", "halfo_m_o_e": "mouth"},
        "margin": 12,
        "weights": weights,
    });
    let plan_file = w.join("plan.json");
    std::fs::write(&plan_file, plan.to_string()).unwrap();
    let seen: serde_json::Value =
        serde_json::from_str(&drive(&["check", &format!("{url}{identity}"), plan_file.to_str().unwrap()])).unwrap();

    // The page loads with no console error and no failed request.
    assert_eq!(seen["problems"], serde_json::json!([]), "{:#}", seen["problems"]);
    // One slider per vocabulary target, in its order.
    assert_eq!(seen["sliders"], serde_json::json!(targets));
    // A slider changes the pixels of its region and nothing else: the eye slider leaves the
    // mouth alone and the mouth slider the eyes.
    for (target, other) in [("raise_eyebrows", "halfo_m_o_e"), ("halfo_m_o_e", "raise_eyebrows")] {
        let moved = &seen["regions"][target];
        assert!(moved["inside"].as_u64().unwrap() > 50, "{target}: {moved}");
        assert_eq!(moved["outside"], 0, "{target} changed pixels outside its region: {moved}");
        let (mine, theirs) = (floats(&moved["box"]), floats(&seen["regions"][other]["box"]));
        assert!(mine[3] < theirs[1] || theirs[3] < mine[1], "the regions' boxes overlap: {mine:?} {theirs:?}");
    }

    // three.js's morphed positions are rhpipe's blend.
    let blended = w.join("blend.glb");
    let pairs: Vec<String> =
        weights.as_object().unwrap().iter().map(|(t, v)| format!("{t}:{}", v.as_f64().unwrap())).collect();
    rhpipe_in(
        "blend",
        w,
        &[
            "method=moved".into(),
            format!("identity={identity}"),
            format!("weights={}", pairs.join(",")),
            format!("out={}", blended.display()),
        ],
    );
    let (mesh, _) = rhpipe_geometry::read_mesh(&blended).unwrap();
    let three = floats(&seen["positions"]["values"]);
    assert_eq!(three.len(), 3 * mesh.positions.len());
    let worst = mesh.positions.iter().flatten().zip(&three).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-5, "three.js and BlendshapeSet::blend differ by {worst}");

    // The grid: every identity, the same weights in every cell.
    let influences = seen["grid"]["influences"].as_array().unwrap();
    assert_eq!(influences.len(), manifest["identities"].as_array().unwrap().len());
    assert!(influences.iter().all(|i| i == &influences[0]), "{influences:?}");
    let set: Vec<f64> = floats(&influences[0][0]);
    for (k, target) in targets.iter().enumerate() {
        assert_eq!(set[k], weights.get(target).and_then(|v| v.as_f64()).unwrap_or(0.0), "{target}");
    }
    // The method switch swaps the files and what is drawn.
    let switch = &seen["methodSwitch"];
    let (before, after) = (switch["before"].as_array().unwrap(), switch["after"].as_array().unwrap());
    assert!(before.iter().all(|u| u.as_str().unwrap().starts_with("glb/moved/")), "{before:?}");
    assert!(after.iter().all(|u| u.as_str().unwrap().starts_with("glb/ground_truth/")), "{after:?}");
    assert_eq!(switch["samePixels"], false);
    // Playback: t = 0 and t = T/2 differ, in the weights and on screen.
    let playback = &seen["playback"];
    assert!(playback["duration"].as_f64().unwrap() > 1.0, "{playback}");
    assert_ne!(playback["influencesAtStart"], playback["influencesAtHalf"]);
    assert_eq!(playback["samePixels"], false);
    drop(server);

    // Without serve=true: the site and a line saying how to serve it; a missing three.js is
    // a clear error.
    let printed = rhpipe_in("view", w, &[format!("out={}", w.join("site2").display())]);
    assert!(printed.contains("viewer: ") && printed.contains("serve=true"), "{printed}");
    let mut args = vec!["view".to_string()];
    args.extend(dag(w));
    args.extend([format!("out={}", w.join("site3").display()), format!("three={}", w.join("nothing").display())]);
    let missing = rhpipe(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!missing.status.success() && stderr(&missing).contains("scripts/setup.sh"), "{}", stderr(&missing));
}
