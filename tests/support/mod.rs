//! Helpers for the end-to-end tests: run the binary, build (broken) releases from the
//! committed sample images, read output tables.
#![allow(dead_code)]

use rhpipe_engine::arrow::array::{Array, StringArray};
use rhpipe_engine::arrow::record_batch::RecordBatch;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;

pub mod png;

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).canonicalize().expect("repository root")
}

pub fn samples() -> PathBuf {
    repo_root().join("tests/data/reghead-samples")
}

/// `rhpipe <args>` from the repository root, without colour.
fn command(args: &[&str]) -> std::process::Command {
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_rhpipe"));
    command.args(args).current_dir(repo_root()).env("NO_COLOR", "1");
    command
}

/// Runs `rhpipe <args>` from the repository root.
pub fn rhpipe(args: &[&str]) -> Output {
    command(args).output().expect("run rhpipe")
}

pub fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}
pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Runs and asserts success, returning stdout.
pub fn rhpipe_ok(args: &[&str]) -> String {
    let out = rhpipe(args);
    assert!(out.status.success(), "rhpipe {args:?} failed:\n{}\n{}", stdout(&out), stderr(&out));
    stdout(&out)
}

/// Copies the tree under `from` to `to` (folders created, files copied).
pub fn copy_tree(from: &Path, to: &Path) {
    for entry in walkdir::WalkDir::new(from).into_iter().flatten() {
        let target = to.join(entry.path().strip_prefix(from).unwrap());
        if entry.file_type().is_dir() {
            std::fs::create_dir_all(&target).unwrap();
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// A fixture DAG computed once for a test binary's tests (they run as threads of one
/// process: `shared` makes the others wait) in `<target tmp>/<name>` (one fixed folder, not
/// a leaked temp dir per run, emptied first): `compute(dir)` writes it. Each test then works
/// in a copy of its cache ([`copy_of_cache`]), so the DAG is not computed once per test side
/// by side on 2 cores, and no test sees another's outputs.
pub fn prepared(shared: &'static OnceLock<PathBuf>, name: &str, compute: impl FnOnce(&Path)) -> &'static Path {
    shared.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
        let _ = std::fs::remove_dir_all(&dir);
        compute(&dir);
        dir
    })
}

/// A fresh work folder holding a copy of `<prepared>/cache` as its `cache`.
pub fn copy_of_cache(prepared: &Path) -> tempfile::TempDir {
    let work = tempfile::tempdir().unwrap();
    copy_tree(&prepared.join("cache"), &work.path().join("cache"));
    work
}

/// One WebDataset sample of the committed release: its key and members in tar order.
#[derive(Clone, Debug)]
pub struct Sample {
    pub key: String,
    pub identity: String,
    pub members: Vec<(String, Vec<u8>)>,
}

/// The 17 samples of the committed release tar.
pub fn release_samples() -> Vec<Sample> {
    let tar = samples().join("webdataset/data/reghead-v1-400-000000.tar");
    let mut archive = tar::Archive::new(std::fs::File::open(tar).expect("sample tar"));
    let mut samples: Vec<Sample> = Vec::new();
    for entry in archive.entries().expect("entries") {
        let mut entry = entry.expect("entry");
        let name = entry.path().expect("path").to_string_lossy().into_owned();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut entry, &mut bytes).expect("read member");
        let key = name.split('.').next().unwrap_or_default().to_string();
        match samples.last_mut() {
            Some(last) if last.key == key => last.members.push((name, bytes)),
            _ => {
                let identity = key.split_once('_').map(|(_, id)| id.to_string()).unwrap_or_default();
                samples.push(Sample { key, identity, members: vec![(name, bytes)] })
            }
        }
    }
    samples
}

/// Writes a release in the official layout: one tar per group of samples, the samples
/// listing, the release manifest and SHA256SUMS (computed from the tars as written).
pub fn write_release(root: &Path, groups: &[Vec<Sample>]) {
    std::fs::create_dir_all(root.join("data")).unwrap();
    std::fs::create_dir_all(root.join("metadata")).unwrap();
    std::fs::create_dir_all(root.join("checksums")).unwrap();
    let mut jsonl = String::new();
    let mut sums = String::new();
    let mut shards = Vec::new();
    for (i, group) in groups.iter().enumerate() {
        let name = format!("test-{i:06}.tar");
        let path = root.join("data").join(&name);
        let mut builder = tar::Builder::new(std::fs::File::create(&path).unwrap());
        for sample in group {
            for (member, bytes) in &sample.members {
                let mut header = tar::Header::new_gnu();
                header.set_size(bytes.len() as u64);
                header.set_mode(0o644);
                header.set_cksum();
                builder.append_data(&mut header, member, bytes.as_slice()).unwrap();
            }
            let images = sample
                .members
                .iter()
                .find(|(m, _)| m.ends_with(".json"))
                .and_then(|(_, b)| serde_json::from_slice::<serde_json::Value>(b).ok())
                .and_then(|j| j["num_expressions"].as_u64())
                .unwrap_or(0);
            jsonl.push_str(&format!(
                "{{\"sample_key\": \"{}\", \"identity\": \"{}\", \"shard\": \"{name}\", \"num_expressions\": {images}}}\n",
                sample.key, sample.identity
            ));
        }
        builder.finish().unwrap();
        drop(builder);
        let bytes = std::fs::read(&path).unwrap();
        let sha = hex::encode(Sha256::digest(&bytes));
        sums.push_str(&format!("{sha}  data/{name}\n"));
        shards.push(format!("{{\"name\": \"{name}\", \"size\": {}, \"sha256\": \"{sha}\"}}", bytes.len()));
    }
    std::fs::write(root.join("metadata/webdataset_samples.jsonl"), jsonl).unwrap();
    std::fs::write(root.join("checksums/SHA256SUMS"), sums).unwrap();
    std::fs::write(root.join("metadata/release_manifest.json"), format!("{{\"shards\": [{}]}}", shards.join(", ")))
        .unwrap();
}

/// The 17 samples split into two tars (9 + 8).
pub fn two_tars() -> Vec<Vec<Sample>> {
    let all = release_samples();
    vec![all[..9].to_vec(), all[9..].to_vec()]
}

/// Rewrites a sample's JSON so its expression list matches its image members.
pub fn resync_json(sample: &mut Sample) {
    let fields: Vec<String> = sample
        .members
        .iter()
        .filter(|(m, _)| !m.ends_with(".json"))
        .map(|(m, _)| m.split_once('.').map(|(_, f)| f.to_string()).unwrap_or_default())
        .collect();
    let json_member = sample.members.iter_mut().find(|(m, _)| m.ends_with(".json")).expect("json member");
    let mut json: serde_json::Value = serde_json::from_slice(&json_member.1).unwrap();
    json["expressions"] = fields
        .iter()
        .map(|f| serde_json::json!({"expression": f.trim_end_matches(".jpg"), "field": f, "original_file": f}))
        .collect();
    json["num_expressions"] = fields.len().into();
    json_member.1 = serde_json::to_vec(&json).unwrap();
}

/// A stage's folder in the cache (`<cache>/<stage>-v<format>`).
pub fn stage_dir(cache: &Path, stage: &str) -> PathBuf {
    rhpipe_engine::store::CacheLayout::new(cache).stage_dir(stage)
}

/// Reads every part of a stage's current output (or rejections) through the engine's reader.
pub fn read_output(cache: &Path, stage: &str, rejections: bool) -> Vec<RecordBatch> {
    let stage_dir = stage_dir(cache, stage);
    let key = std::fs::read_to_string(stage_dir.join("LATEST")).expect("LATEST").trim().to_string();
    let dir = if rejections { stage_dir.join(&key).join("rejections") } else { stage_dir.join(&key) };
    let mut parts: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.extension().is_some_and(|e| e == "parquet") && !p.file_name().unwrap().to_string_lossy().starts_with('.')
        })
        .collect();
    parts.sort();
    parts.iter().flat_map(|p| rhpipe_engine::store::read_parquet(p).unwrap()).collect()
}

/// One string column of a set of batches.
pub fn column(batches: &[RecordBatch], name: &str) -> Vec<Option<String>> {
    let mut out = Vec::new();
    for batch in batches {
        let array = batch.column_by_name(name).unwrap_or_else(|| panic!("no column {name}"));
        let strings = array.as_any().downcast_ref::<StringArray>().expect("utf8 column");
        out.extend((0..strings.len()).map(|i| strings.is_valid(i).then(|| strings.value(i).to_string())));
    }
    out
}

/// (identity, code) of every rejection, sorted.
pub fn rejection_codes(cache: &Path) -> Vec<(String, String)> {
    let batches = read_output(cache, "ingest", true);
    let ids = column(&batches, "identity");
    let codes = column(&batches, "code");
    let mut pairs: Vec<(String, String)> = ids.into_iter().zip(codes).map(|(i, c)| (i.unwrap(), c.unwrap())).collect();
    pairs.sort();
    pairs
}

/// Distinct identities in the ingest output.
pub fn ingested_identities(cache: &Path) -> Vec<String> {
    let mut ids: Vec<String> = column(&read_output(cache, "ingest", false), "identity").into_iter().flatten().collect();
    ids.dedup();
    ids.sort();
    ids.dedup();
    ids
}

/// Runs `rhpipe <args>` like [`rhpipe`] and returns, with its output, its peak resident set
/// in KiB: the kernel's `ru_maxrss` of that one child, from `wait4` (`getrusage` of the
/// children would give the largest of every run of the test).
pub fn rhpipe_with_peak_rss(args: &[&str]) -> (Output, u64) {
    use std::io::Read;
    use std::os::unix::process::ExitStatusExt;
    // Reaped by `wait4` below, which clippy does not know.
    #[allow(clippy::zombie_processes)]
    let mut child = command(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run rhpipe");
    let drain = |mut pipe: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            pipe.read_to_end(&mut bytes).expect("read rhpipe's output");
            bytes
        })
    };
    let (out, err) = (drain(Box::new(child.stdout.take().unwrap())), drain(Box::new(child.stderr.take().unwrap())));
    let (mut status, mut usage) = (0, unsafe { std::mem::zeroed::<libc::rusage>() });
    // SAFETY: `status` and `usage` are valid for writes; the child is ours and not yet
    // waited for (std's `Child` never waits on its own).
    let waited = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut usage) };
    assert_eq!(waited, child.id() as libc::pid_t, "wait4: {}", std::io::Error::last_os_error());
    let output = Output {
        status: std::process::ExitStatus::from_raw(status),
        stdout: out.join().unwrap(),
        stderr: err.join().unwrap(),
    };
    (output, usage.ru_maxrss as u64)
}

/// An imported method's blendshapes made from the fixture's reconstructions (corresponded,
/// cheap): per identity under `meshes`, `<out>/<identity>/<expression>.glb` for each
/// vocabulary expression, `edit(k, expression, neutral)` (k: the expression's index).
pub fn write_blendshape_method(
    meshes: &Path,
    out: &Path,
    edit: impl Fn(usize, &str, &rhpipe_geometry::Mesh) -> rhpipe_geometry::Mesh,
) {
    let vocabulary = rhpipe_stages::release::vocabulary();
    for entry in std::fs::read_dir(meshes).unwrap().flatten() {
        let identity = entry.file_name().to_string_lossy().to_string();
        let Some(neutral) = std::fs::read_dir(entry.path())
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .find(|p| p.file_stem().is_some_and(|s| s == vocabulary.neutral.as_str()))
        else {
            continue;
        };
        let Ok((mesh, _)) = rhpipe_geometry::read_mesh(&neutral) else { continue };
        std::fs::create_dir_all(out.join(&identity)).unwrap();
        for (k, expression) in vocabulary.expressions.iter().enumerate() {
            let moved = edit(k, expression, &mesh);
            rhpipe_geometry::gltf_io::write_glb(&moved, &out.join(&identity).join(format!("{expression}.glb")))
                .unwrap();
        }
    }
}
