//! `rhpipe bench fixture`: the built-in fixture's generation time and what it offers
//! registration.

use anyhow::{bail, Context};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `rhpipe bench fixture [identities=64] [resolution=R] [out=DIR] [measure=DIR] [sheet=PNG]`:
/// generates a fixture (timed) and measures what it offers registration
/// (`rhpipe_fixture::stats`); `measure=DIR` measures an existing fixture instead (any
/// generation), `sheet=PNG` also writes a contact sheet beside three release samples.
pub fn bench_fixture(args: &[String]) -> anyhow::Result<()> {
    let mut config = rhpipe_fixture::FixtureConfig { identities: 64, ..Default::default() };
    let (mut measure, mut sheet, mut out) = (None, None, None);
    for arg in args {
        match arg.split_once('=') {
            Some(("identities", n)) => config.identities = n.parse().context("identities=N")?,
            Some(("resolution", n)) => config.resolution = n.parse().context("resolution=R")?,
            Some(("seed", n)) => config.seed = n.parse().context("seed=S")?,
            Some(("out", p)) => out = Some(PathBuf::from(p)),
            Some(("measure", p)) => measure = Some(PathBuf::from(p)),
            Some(("sheet", p)) => sheet = Some(PathBuf::from(p)),
            _ => bail!("unknown argument `{arg}`; expected identities=N, resolution=R, seed=S, out=DIR, measure=DIR, sheet=PNG"),
        }
    }
    let work = tempfile::tempdir()?;
    let dir = match measure {
        Some(dir) => dir,
        None => {
            config.out = out.unwrap_or_else(|| work.path().join("fixture"));
            let vocabulary = rhpipe_stages::release::vocabulary();
            let start = Instant::now();
            rhpipe_fixture::generate(&config, &vocabulary.expressions, &vocabulary.neutral)?;
            println!(
                "generated {} identities at resolution {} in {:.1} s ({} threads)",
                config.identities,
                config.resolution,
                start.elapsed().as_secs_f64(),
                crate::rayon_threads()
            );
            config.out.clone()
        }
    };
    let stats = rhpipe_fixture::stats::measure(&dir)?;
    let (eyes, mouths): (Vec<f64>, Vec<f64>) = stats.front_view.iter().map(|(_, e, m)| (*e, *m)).unzip();
    let least = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "fixture {}: {} identities, grid cell {:.5}, {:.0} triangles per reconstruction",
        dir.display(),
        stats.identities,
        stats.cell,
        stats.mean_triangles
    );
    println!("{:<34} {:>10} {:>10}", "front view (share of head pixels)", "eye", "mouth");
    println!("{:<34} {:>10.4} {:>10.4}", "  least over identities", least(&eyes), least(&mouths));
    println!("{:<34} {:>10.4} {:>10.4}", "  mean", mean(&eyes), mean(&mouths));
    println!("{:<34} {:>10} {:>10}", "ground-truth motion (moving vertices)", "eye", "mouth");
    println!("{:<34} {:>10} {:>10}", "  vertices", stats.eye.moving_vertices, stats.mouth.moving_vertices);
    println!("{:<34} {:>10.2} {:>10.2}", "  mean displacement, cells", stats.eye.mean_cells, stats.mouth.mean_cells);
    println!("{:<34} {:>10.3} {:>10.3}", "  share along the normal", stats.eye.along_normal, stats.mouth.along_normal);
    println!("{:<34} {:>10.3}", "  eye vertices static when closed", stats.eye_static_when_closed);
    println!("{:<34} {:>10} {:>10}", "distance from close_m_o_e, cells", "eye", "mouth");
    for (expression, eye, mouth) in &stats.amplitude {
        println!("{:<34} {:>10.2} {:>10.2}", format!("  {expression}"), eye, mouth);
    }
    if let Some(sheet) = sheet {
        rhpipe_fixture::stats::contact_sheet(&dir, Path::new("tests/data/reghead-samples/images"), 4, 128, &sheet)?;
        println!("contact sheet: {}", sheet.display());
    }
    Ok(())
}
