//! `rhpipe bench release [identities=1000,33724] [per_tar=400] [out=DIR]`: the engine at the
//! release's size. Writes a WebDataset release of tiny JPEGs in the real layout (tars of
//! `per_tar` samples, per-sample JSON, `webdataset_samples.jsonl`, the release manifest and
//! `SHA256SUMS`: `rhpipe_fixture::write_webdataset`, the fixture's own writer), then times
//! `rhpipe run stage=catalog` cold with decoding on and off, the cached no-op re-run,
//! `rhpipe dag` and `rhpipe status`, each a fresh process with its peak RSS.

use anyhow::{bail, Context};
use rhpipe_fixture::{write_webdataset, ReleaseSample, ReleaseShards};
use std::path::PathBuf;
use std::time::Instant;

pub fn bench_release(args: &[String]) -> anyhow::Result<()> {
    let (mut sizes, mut per_tar, mut out) = (vec![1000usize, 33_724], 400usize, None);
    for arg in args {
        match arg.split_once('=') {
            Some(("identities", list)) => {
                sizes = list.split(',').map(str::parse).collect::<Result<_, _>>().context("identities=N[,M...]")?
            }
            Some(("per_tar", n)) => per_tar = n.parse().context("per_tar=N")?,
            Some(("out", p)) => out = Some(PathBuf::from(p)),
            _ => bail!("unknown argument `{arg}`; expected identities=N[,M...], per_tar=N, out=DIR"),
        }
    }
    let work = tempfile::tempdir()?;
    let root = out.unwrap_or_else(|| work.path().to_path_buf());
    let vocabulary = rhpipe_stages::release::vocabulary();
    let images = tiny_images(&vocabulary.expressions)?;
    println!(
        "release benchmark: tiny {}-byte JPEGs, {per_tar} identities per tar, {} threads",
        images[0].1.len(),
        crate::rayon_threads()
    );
    println!("{:>10} {:<40} {:>9} {:>12} {:>10}", "identities", "command", "seconds", "images/s", "RSS MB");
    for identities in sizes {
        let release = root.join(format!("release-{identities}"));
        let started = Instant::now();
        let names: Vec<String> = (0..identities).map(|i| format!("id{i:06}")).collect();
        let samples = names.iter().map(|name| ReleaseSample { identity: name, split: "train", images: &images });
        let shards = ReleaseShards { release: "rhpipe-bench", prefix: &format!("reghead-bench-{per_tar}"), per_tar };
        write_webdataset(&release, &shards, samples)?;
        println!("{identities:>10} {:<40} {:>9.2}", "write the release", started.elapsed().as_secs_f64());
        let count = (identities * images.len()) as f64;
        let root_arg = format!("ingest.root={}", release.display());
        for (label, decode, command) in [
            ("run stage=catalog, decode on (cold)", "true", "run"),
            ("run stage=catalog, decode off (cold)", "false", "run"),
            ("run stage=catalog (cached, no-op)", "false", "run"),
            ("dag", "false", "dag"),
            ("status", "false", "status"),
        ] {
            let cache = format!("cache={}", root.join(format!("cache-{identities}-{decode}")).display());
            let decode = format!("ingest.decode={decode}");
            let mut words = vec![command, "manifest=manifests/reghead-samples.yaml", &root_arg, &decode, &cache];
            if command == "run" {
                words.push("stage=catalog");
            }
            let (seconds, rss_kib, _) = crate::child::measured(&std::env::current_exe()?, &words)?;
            let rate = if label.contains("cold") { format!("{:.0}", count / seconds) } else { String::new() };
            println!("{identities:>10} {label:<40} {seconds:>9.2} {rate:>12} {:>10.0}", rss_kib as f64 / 1024.0);
        }
        std::fs::remove_dir_all(&release).with_context(|| release.display().to_string())?;
    }
    Ok(())
}

/// One 16 x 16 JPEG per expression, of its own grey.
fn tiny_images(expressions: &[String]) -> anyhow::Result<Vec<(String, Vec<u8>)>> {
    let mut out = Vec::new();
    for (k, expression) in expressions.iter().enumerate() {
        let image = image::RgbImage::from_pixel(16, 16, image::Rgb([(20 * k) as u8, 128, 200]));
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90).encode_image(&image)?;
        out.push((expression.clone(), jpeg));
    }
    Ok(out)
}
