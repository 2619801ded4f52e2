//! `rhpipe bench view`: the viewer in headless Chromium (software WebGL: SwiftShader, so the
//! numbers compare builds and scene sizes, not GPUs): each GLB's load time and size, the
//! time to the first frame, and the frame time with 1, 4, 9 and 16 cells of the grid.

use anyhow::Context;
use rhpipe_engine::Engine;
use rhpipe_viewer::{browser_driver, serve, write_site, ViewOptions};
use std::collections::BTreeMap;

/// `rhpipe bench view [key=value ...]`: runs the DAG to `register` (the fixture by default),
/// writes the viewer's site of `register.methods` into a temporary folder, serves it on
/// loopback and drives it with `viewer/browser/drive.js bench`.
pub fn bench_view(engine: &Engine) -> anyhow::Result<()> {
    engine.run(&rhpipe_engine::RunOptions { target: Some("register".into()), ..Default::default() })?;
    let folder = tempfile::tempdir()?;
    let options = ViewOptions {
        out: folder.path().to_path_buf(),
        methods: None,
        identities: None,
        animations: None,
        three: ViewOptions::default_three(),
    };
    let site = write_site(engine, &options)?;
    let (sender, receiver) = std::sync::mpsc::channel();
    let root = folder.path().to_path_buf();
    // The server lives until the process ends (the benchmark's last step).
    std::thread::spawn(move || {
        serve(&root, 0, |address| {
            let _ = sender.send(address);
        })
    });
    let address = receiver.recv().context("the viewer's server did not start")?;
    let output = std::process::Command::new("node")
        .arg(browser_driver())
        .args(["bench", &format!("http://{address}/index.html")])
        .output()
        .context("node runs the browser driver (scripts/setup.sh installs node, puppeteer-core and chromium)")?;
    anyhow::ensure!(output.status.success(), "drive.js bench: {}", String::from_utf8_lossy(&output.stderr));
    let seen: serde_json::Value = serde_json::from_slice(&output.stdout)?;
    let number = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);

    println!(
        "view benchmark: {} identities, methods {}; headless Chromium, WebGL renderer `{}`",
        site.identities,
        site.methods.join(", "),
        seen["renderer"].as_str().unwrap_or("unknown")
    );
    println!("page ready (navigation to every GLB of the first view drawn): {:.0} ms", number(&seen["pageReadyMs"]));
    println!("first frame (GLBs fetched and parsed, scenes built, drawn):   {:.0} ms", number(&seen["firstFrameMs"]));
    // Per kind of file (a method's blendshapes: one GLB per identity; the targets: one per
    // identity and expression), the files written and their mean size, the files the page
    // loaded and their mean load time.
    let kind = |path: &str| match path.split('/').collect::<Vec<_>>()[..] {
        ["glb", method, _] => format!("blendshapes: {method}"),
        [first, ..] => first.to_string(),
        [] => String::new(),
    };
    let mut kinds: BTreeMap<String, (usize, u64, usize, f64)> = BTreeMap::new();
    for (path, bytes) in &site.glbs {
        let entry = kinds.entry(kind(path)).or_default();
        entry.0 += 1;
        entry.1 += bytes;
    }
    for load in seen["loads"].as_array().into_iter().flatten() {
        let entry = kinds.entry(kind(load["url"].as_str().unwrap_or(""))).or_default();
        entry.2 += 1;
        entry.3 += number(&load["ms"]);
    }
    println!("{:<28} {:>8} {:>10} {:>8} {:>14}", "GLB", "written", "MB/file", "loaded", "load ms/file");
    for (kind, (written, bytes, loaded, ms)) in &kinds {
        let mb = *bytes as f64 / 1e6 / (*written).max(1) as f64;
        println!("{kind:<28} {written:>8} {mb:>10.2} {loaded:>8} {:>14.1}", ms / (*loaded).max(1) as f64);
    }
    println!("grid of `{}`, the canvas 1400 x 800 less the panel:", seen["gridMethod"].as_str().unwrap_or("?"));
    println!("{:<28} {:>14} {:>12}", "grid cells", "ms/frame", "frames/s");
    for cells in ["1", "4", "9", "16"] {
        let ms = number(&seen["frames"][cells]);
        println!("{cells:<28} {ms:>14.1} {:>12.1}", 1000.0 / ms);
    }
    Ok(())
}
