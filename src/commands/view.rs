//! `rhpipe view`: writes the blendshape viewer's site (crate `viewer/`) and, with
//! `serve=true`, serves it on loopback.

use crate::args::{CommandKeys, Control};
use anyhow::Context;
use rhpipe_engine::Engine;
use rhpipe_viewer::{serve, write_site, ViewOptions};

/// `view`'s own keys.
pub const KEYS: [&str; 6] = ["methods", "identities", "animations", "serve", "port", "three"];

/// The port `serve=true` uses unless `port=` names another (0: any free one).
const DEFAULT_PORT: u16 = 8731;

pub fn view(engine: &Engine, control: &Control, keys: &CommandKeys) -> anyhow::Result<()> {
    let stage = control.stage.as_deref().unwrap_or("register");
    anyhow::ensure!(stage == "register", "stage={stage}: the viewer shows stage=register's blendshapes");
    let report: rhpipe_stages::report::ReportConfig = engine.tree().section("report")?;
    // Beside the report by default: its index.html links `viewer/index.html`.
    let out = control.out.clone().unwrap_or_else(|| report.out.join("viewer"));
    let options = ViewOptions {
        out: out.clone(),
        methods: keys.list("methods"),
        identities: keys.list("identities"),
        animations: keys.path("animations"),
        three: keys.path("three").unwrap_or_else(ViewOptions::default_three),
    };
    let site = write_site(engine, &options)?;
    let bytes: u64 = site.glbs.iter().map(|g| g.1).sum();
    println!(
        "viewer: {} ({} identities, methods {}; {} GLBs, {:.1} MB)",
        site.index.display(),
        site.identities,
        site.methods.join(", "),
        site.glbs.len(),
        bytes as f64 / 1e6
    );
    if !keys.flag("serve")? {
        println!("viewer: serve it with `rhpipe view serve=true` (a browser does not load GLBs from file://)");
        return Ok(());
    }
    let port = keys.number("port")?.unwrap_or(DEFAULT_PORT);
    serve(&out, port, |address| {
        println!("viewer: http://{address}/index.html  (Ctrl-C stops)");
        use std::io::Write;
        let _ = std::io::stdout().flush();
    })
    .with_context(|| format!("serving {} on 127.0.0.1:{port}", out.display()))
}
