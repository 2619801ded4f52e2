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
    // Per kind of file (the methods' blendshapes, the targets), its mean load time and size.
    let sizes: BTreeMap<&str, u64> = site.glbs.iter().map(|(path, bytes)| (path.as_str(), *bytes)).collect();
    let mut kinds: BTreeMap<String, (usize, f64, u64)> = BTreeMap::new();
    for load in seen["loads"].as_array().into_iter().flatten() {
        let url = load["url"].as_str().unwrap_or("");
        let kind = match url.split('/').collect::<Vec<_>>()[..] {
            ["glb", method, _] => format!("blendshapes: {method}"),
            [first, ..] => first.to_string(),
            [] => continue,
        };
        let entry = kinds.entry(kind).or_default();
        *entry = (entry.0 + 1, entry.1 + number(&load["ms"]), entry.2 + sizes.get(url).copied().unwrap_or(0));
    }
    println!("{:<28} {:>6} {:>14} {:>12}", "GLB", "files", "load ms/file", "MB/file");
    for (kind, (files, ms, bytes)) in &kinds {
        println!("{kind:<28} {files:>6} {:>14.1} {:>12.2}", ms / *files as f64, *bytes as f64 / 1e6 / *files as f64);
    }
    println!("{:<28} {:>14} {:>12}", "grid cells", "ms/frame", "frames/s");
    for cells in ["1", "4", "9", "16"] {
        let ms = number(&seen["frames"][cells]);
        println!("{cells:<28} {ms:>14.1} {:>12.1}", 1000.0 / ms);
    }
    Ok(())
}
