//! `rhpipe view`: the registered blendshapes in a browser — a slider per vocabulary target,
//! the methods side by side with the target reconstruction, a grid of identities driven by
//! the same weights, playback of animated GLBs (`rhpipe retarget`'s), screenshots.
//!
//! [`write_site`] writes a static site: the page (`web/`, compiled in), three.js (npm
//! `three`, vendored by `scripts/setup.sh` into `.tools/` and copied beside the page: no CDN,
//! no network), `manifest.json` (what there is to show) and the GLBs: per method and
//! identity the `export` GLB, per identity and expression the aligned reconstruction, and the
//! fixture's ground truth (in the canonical frame) where `register.ground_truth` names it.
//! A browser does not `fetch()` files over `file://`, so [`serve`] serves the folder on
//! loopback.

mod serve;
mod site;

pub use serve::serve;

/// The browser driver (`viewer/browser/drive.js`: puppeteer-core on Debian's chromium) that
/// the viewer's test and `rhpipe bench view` run with node.
pub fn browser_driver() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("browser/drive.js")
}
pub use site::{write_site, Site, ViewOptions};

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error(transparent)]
    Engine(#[from] rhpipe_engine::EngineError),
    #[error("{}: {source}", path.display())]
    Io { path: std::path::PathBuf, source: std::io::Error },
    #[error(transparent)]
    Mesh(#[from] rhpipe_geometry::MeshError),
    #[error("{0}")]
    Data(String),
    #[error(transparent)]
    Blendshapes(#[from] rhpipe_stages::register::BlendshapeError),
    #[error(
        "three.js is not at {}: `bash scripts/setup.sh` installs it (npm `three`), or name another with three=DIR",
        .0.display()
    )]
    NoThree(std::path::PathBuf),
}
