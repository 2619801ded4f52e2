//! `rhpipe bench ingest`: ingestion throughput on the real sample images, repeated into a
//! release of at least `images=N` images (default 2,000), with JPEG decoding on and off,
//! through the whole engine (scan, hash, decode, Parquet write). With `python=true` (the
//! default; the Python of `.venv`, which `scripts/setup.sh` fills) it also times `bench/ingest_reference.py`,
//! the tarfile + hashlib + Pillow loop people write instead.

use anyhow::{bail, Context};
use rhpipe_engine::{ConfigTree, Engine, RunOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

pub fn bench_ingest(args: &[String]) -> anyhow::Result<()> {
    let mut images = 2000usize;
    let mut source = PathBuf::from("tests/data/reghead-samples/webdataset");
    let mut python = true;
    for arg in args {
        match arg.split_once('=') {
            Some(("images", n)) => images = n.parse().context("images=N")?,
            Some(("source", p)) => source = PathBuf::from(p),
            Some(("python", v)) => python = v == "true",
            _ => bail!("unknown argument `{arg}`; expected images=N, source=PATH, python=true|false"),
        }
    }
    let work = tempfile::tempdir()?;
    let release = work.path().join("release");
    let count = build_repeated_release(&source, &release, images)?;
    println!(
        "ingest benchmark: {count} images ({} identities x 10), 1 tar, {} threads",
        count / 10,
        crate::rayon_threads()
    );
    println!("{:<28} {:>10} {:>12}", "tool", "seconds", "images/s");
    for decode in [true, false] {
        let cache = work.path().join(format!("cache-{decode}"));
        let seconds = time_ingest(&release, &cache, decode)?;
        println!("{:<28} {:>10.3} {:>12.0}", format!("rhpipe ingest decode={decode}"), seconds, count as f64 / seconds);
    }
    if python {
        for decode in [true, false] {
            match time_python(&release, decode) {
                Ok(seconds) => println!(
                    "{:<28} {:>10.3} {:>12.0}",
                    format!("python reference decode={decode}"),
                    seconds,
                    count as f64 / seconds
                ),
                Err(e) => println!("python reference: not run ({e:#})"),
            }
        }
    }
    Ok(())
}

/// Writes one tar with the samples of `source` repeated under new keys until `images`.
fn build_repeated_release(source: &Path, release: &Path, images: usize) -> anyhow::Result<usize> {
    let tar_path = std::fs::read_dir(source.join("data"))
        .with_context(|| format!("{}: no data/ folder", source.display()))?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "tar"))
        .context("no .tar shard in the source release")?;
    let mut members: Vec<(String, Vec<u8>)> = Vec::new();
    let mut archive = tar::Archive::new(std::fs::File::open(&tar_path)?);
    for entry in archive.entries()? {
        let mut entry = entry?;
        let name = entry.path()?.to_string_lossy().into_owned();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut entry, &mut bytes)?;
        members.push((name, bytes));
    }
    std::fs::create_dir_all(release.join("data"))?;
    let out = std::fs::File::create(release.join("data/bench-000000.tar"))?;
    let mut builder = tar::Builder::new(out);
    let per_round = members.iter().filter(|(n, _)| n.ends_with(".jpg")).count().max(1);
    let rounds = images.div_ceil(per_round);
    let mut written = 0;
    for round in 0..rounds {
        for (name, bytes) in &members {
            let (key, field) = name.split_once('.').unwrap_or((name, ""));
            let new_key = format!("r{round:04}x{key}");
            let data = if field == "json" {
                let mut json: serde_json::Value = serde_json::from_slice(bytes)?;
                let identity = format!("r{round:04}x{}", json["identity"].as_str().unwrap_or_default());
                json["identity"] = identity.into();
                json["sample_key"] = new_key.clone().into();
                serde_json::to_vec(&json)?
            } else {
                written += 1;
                bytes.clone()
            };
            let mut header = tar::Header::new_gnu();
            header.set_size(data.len() as u64);
            header.set_mode(0o644);
            header.set_cksum();
            builder.append_data(&mut header, format!("{new_key}.{field}"), data.as_slice())?;
        }
    }
    builder.finish()?;
    Ok(written)
}

fn time_ingest(release: &Path, cache: &Path, decode: bool) -> anyhow::Result<f64> {
    let registry = rhpipe_stages::registry();
    let mut tree = ConfigTree::new(registry.default_config());
    let layer: serde_yaml::Value = serde_yaml::from_str(&format!(
        "{{cache: '{}', ingest: {{root: '{}', layout: webdataset, decode: {decode}}}}}",
        cache.display(),
        release.display()
    ))?;
    tree.merge(&layer, "bench")?;
    let engine = Engine::new(registry, tree, Vec::new())?;
    let started = Instant::now();
    engine.run(&RunOptions { target: Some("ingest".into()), ..RunOptions::default() })?;
    Ok(started.elapsed().as_secs_f64())
}

fn time_python(release: &Path, decode: bool) -> anyhow::Result<f64> {
    let script = Path::new("bench/ingest_reference.py");
    if !script.is_file() {
        bail!("{} not found (run from the repository root)", script.display());
    }
    // The project's venv (scripts/setup.sh installs Pillow there), else `python3`.
    let python = std::env::var("RHPIPE_PYTHON")
        .ok()
        .or_else(|| Path::new(".venv/bin/python").is_file().then(|| ".venv/bin/python".to_string()));
    let output = std::process::Command::new(python.as_deref().unwrap_or("python3"))
        .arg(script)
        .arg(release.join("data/bench-000000.tar"))
        .arg(if decode { "--decode" } else { "--no-decode" })
        .output()
        .context("python3")?;
    if !output.status.success() {
        bail!("{}", String::from_utf8_lossy(&output.stderr).trim());
    }
    let text = String::from_utf8_lossy(&output.stdout);
    text.trim()
        .lines()
        .last()
        .and_then(|l| l.trim().parse().ok())
        .context("the script prints its seconds on the last line")
}
