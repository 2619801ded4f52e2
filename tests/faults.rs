//! Fault injection on a small real DAG (the release's 17 identities, plus clones, with
//! generated meshes, through `align`):
//!
//! - the malformed-input corpus: 27 broken inputs (WebDataset samples, mesh files,
//!   annotation rows, meshes that import but cannot align), each with the rejection code it
//!   must give, all in one run that still completes for every clean identity; the traversal
//!   identity never makes rhpipe read outside `import.root`;
//! - a flipped byte and a truncation in cached shards: `status` shows them, the next run
//!   recomputes them to the same bytes;
//! - 2 and 3 concurrent `rhpipe run` on one empty cache, 20 trials each;
//! - kill -9 at 20 seeded moments, each resumed to outputs identical to an uninterrupted run.

mod support;

use rhpipe_geometry::gltf_io::write_glb;
use rhpipe_geometry::obj::write_obj;
use rhpipe_geometry::shapes::icosphere;
use rhpipe_geometry::Mesh;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use support::*;

/// An asymmetric head-like shape (no symmetry for ICP to slide along), small enough to be quick.
fn head(size: f32) -> Mesh {
    let mut mesh = icosphere([0.0; 3], 1.0, 3);
    for p in &mut mesh.positions {
        let snout = 0.45 * (-((p[0] * p[0] + (p[1] + 0.15).powi(2)) / 0.08)).exp() * p[2].max(0.0);
        *p = [size * (0.9 * p[0] + 0.1 * p[1] * p[0]), size * 0.8 * p[1], size * (0.7 * p[2] + snout)];
    }
    mesh.compute_normals();
    mesh
}

/// A copy of a release sample under a new identity (and sample key).
fn clone_sample(base: &Sample, identity: &str, key: &str) -> Sample {
    let members = base
        .members
        .iter()
        .map(|(name, bytes)| {
            let renamed = name.replacen(&base.key, key, 1);
            if !name.ends_with(".json") {
                return (renamed, bytes.clone());
            }
            let mut json: serde_json::Value = serde_json::from_slice(bytes).unwrap();
            json["identity"] = identity.into();
            json["identity_dir"] = identity.into();
            json["sample_key"] = key.into();
            (renamed, serde_json::to_vec(&json).unwrap())
        })
        .collect();
    Sample { key: key.to_string(), identity: identity.to_string(), members }
}

fn set_json(sample: &mut Sample, field: &str, value: &str) {
    let (_, bytes) = sample.members.iter_mut().find(|(m, _)| m.ends_with(".json")).unwrap();
    let mut json: serde_json::Value = serde_json::from_slice(bytes).unwrap();
    json[field] = value.into();
    *bytes = serde_json::to_vec(&json).unwrap();
}

fn member<'a>(sample: &'a mut Sample, suffix: &str) -> &'a mut Vec<u8> {
    &mut sample.members.iter_mut().find(|(m, _)| m.ends_with(suffix)).unwrap().1
}

/// A mesh file of one case: written in place of the identity's `frown` mesh.
enum BadMesh {
    Missing,
    Bytes(&'static str, Vec<u8>),
    Obj(&'static str),
    TruncatedGlb,
    Scaled(f32),
    Shifted(f32),
}

/// The corpus: a release (two tars + a third whose checksum fails), meshes, annotations.
struct Corpus {
    images: PathBuf,
    meshes: PathBuf,
    annotations: PathBuf,
    /// (identity, expected rejection code), one per broken input.
    expected: Vec<(String, &'static str)>,
    clean: Vec<String>,
}

fn write_corpus(root: &Path, broken: bool) -> Corpus {
    let real = release_samples();
    let mut first: Vec<Sample> = real[..9].to_vec();
    let mut second: Vec<Sample> = real[9..].to_vec();
    let mut third: Vec<Sample> = Vec::new();
    let mut expected: Vec<(String, &'static str)> = Vec::new();
    let mut meshes_of: BTreeMap<String, BadMesh> = BTreeMap::new();
    let mut annotations = String::from("identity,expression,target,annotator,verdict,reason,time\n");
    let mut n = 100;
    let mut clone = |tar: &mut Vec<Sample>| -> usize {
        n += 1;
        tar.push(clone_sample(&real[n % 17], &format!("id{n}"), &format!("{:08}_id{n}", n)));
        tar.len() - 1
    };
    if broken {
        type SampleCase = (&'static str, fn(&mut Sample));
        let sample_cases: [SampleCase; 12] = [
            ("corrupt_image", |s| {
                let bytes = member(s, ".frown.jpg");
                bytes.truncate(bytes.len() / 3);
            }),
            // A decompression bomb's header: refused before a pixel is decoded.
            ("oversized_image", |s| *member(s, ".frown.jpg") = png::png_declaring(20000, 20000)),
            ("corrupt_image", |s| member(s, ".halfo_m_o_e.jpg")[..16].fill(0)),
            ("missing_expression", |s| {
                s.members.retain(|(m, _)| !m.ends_with(".close_m_smile.jpg"));
                resync_json(s);
            }),
            ("duplicate_member", |s| {
                let copy = s.members[0].clone();
                s.members.insert(1, copy);
            }),
            ("unsafe_name", |s| {
                set_json(s, "identity", "../../../evil003");
                s.identity = "../../../evil003".into();
            }),
            ("unsafe_name", |s| {
                set_json(s, "identity", "id 7");
                s.identity = "id 7".into();
            }),
            ("missing_json", |s| s.members.retain(|(m, _)| !m.ends_with(".json"))),
            ("bad_sample_json", |s| *member(s, ".json") = b"{\"identity\": ".to_vec()),
            ("json_mismatch", |s| set_json(s, "sample_key", "00009999_id999")),
            ("metadata_mismatch", |s| s.identity = format!("{}x", s.identity)),
            ("unknown_expression", |s| {
                let copy = (format!("{}.smirk.jpg", s.key), member(s, ".frown.jpg").clone());
                s.members.push(copy);
                resync_json(s);
            }),
        ];
        for (code, break_it) in sample_cases {
            let i = clone(&mut first);
            let identity_before = first[i].identity.clone();
            break_it(&mut first[i]);
            // Rejections name the identity as the sample's JSON gives it (the listing's for a
            // sample without a usable JSON).
            let named = match code {
                "unsafe_name" => first[i].identity.clone(),
                _ => identity_before,
            };
            expected.push((named, code));
        }
        let i = clone(&mut second);
        let key = format!("{:08}_dup", 900);
        let duplicate = clone_sample(&second[i], &second[i].identity, &key);
        expected.push((duplicate.identity.clone(), "duplicate_identity"));
        second.push(duplicate);
        let i = clone(&mut second);
        second[i].members.retain(|(m, _)| !m.ends_with(".raise_eyebrows.jpg")); // still listed in its JSON
        expected.push((second[i].identity.clone(), "missing_member"));
        let i = clone(&mut third);
        expected.push((third[i].identity.clone(), "checksum_mismatch"));

        let mesh_cases: Vec<(&'static str, BadMesh)> = vec![
            ("missing_mesh", BadMesh::Missing),
            (
                "invalid_mesh",
                BadMesh::Bytes("glb", (0..600u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect()),
            ),
            ("invalid_mesh", BadMesh::Obj("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")),
            ("too_few_triangles", BadMesh::Obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")),
            ("invalid_mesh", BadMesh::Obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n")),
            ("invalid_mesh", BadMesh::Obj("# nothing here\n")),
            ("invalid_mesh", BadMesh::Obj("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")),
            ("invalid_mesh", BadMesh::TruncatedGlb),
            ("extent_mismatch", BadMesh::Scaled(1000.0)),
            ("alignment_failed", BadMesh::Shifted(40.0)),
        ];
        for (code, mesh) in mesh_cases {
            let i = clone(&mut second);
            expected.push((second[i].identity.clone(), code));
            meshes_of.insert(second[i].identity.clone(), mesh);
        }
        // Rows after the identity: expression, target, annotator, verdict, reason, time.
        let vote_cases = [
            ("bad_annotation", ",,image,,accept,,1"),
            ("bad_annotation", ",,image,ann_a,maybe,,1"),
            ("bad_annotation", ",,face,ann_a,accept,,1"),
            ("bad_annotation", ",frown,image,ann_a,accept,,later"),
            ("annotator_reject", ",,mesh,ann_a,reject,blurry,1\n{id},,mesh,ann_b,reject,broken,2"),
        ];
        for (code, row) in vote_cases {
            let i = clone(&mut first);
            let identity = first[i].identity.clone();
            annotations.push_str(&format!("{identity}{}\n", row.replace("{id}", &identity)));
            expected.push((identity, code));
        }
    }
    let images = root.join("release");
    let groups: Vec<Vec<Sample>> = [first, second, third].into_iter().filter(|g| !g.is_empty()).collect();
    write_release(&images, &groups);
    if groups.len() == 3 {
        // The third tar changes after its checksum was recorded.
        let tar = images.join("data/test-000002.tar");
        let mut bytes = std::fs::read(&tar).unwrap();
        bytes[700] ^= 0xff;
        std::fs::write(&tar, bytes).unwrap();
    }
    let meshes = root.join("meshes");
    let listed: BTreeSet<String> = groups.iter().flatten().map(|s| s.identity.clone()).collect();
    for identity in &listed {
        if identity.contains('/') || identity.contains(' ') {
            continue;
        }
        write_meshes(&meshes, identity, meshes_of.get(identity));
    }
    if broken {
        // Bait for the traversal identity: were `import.root/../../../evil003` ever read, this
        // complete, valid identity would import (`root` is three folders deep in the test's
        // temporary directory, so the bait stays inside it).
        write_meshes(&meshes.join("../../.."), "evil003", None);
    }
    let annotations_path = root.join("annotations.csv");
    std::fs::write(&annotations_path, annotations).unwrap();
    let rejected: BTreeSet<&str> = expected.iter().map(|(i, _)| i.as_str()).collect();
    let clean = listed.iter().filter(|i| !rejected.contains(i.as_str()) && !i.ends_with('x')).cloned().collect();
    Corpus { images, meshes, annotations: annotations_path, expected, clean }
}

fn write_meshes(meshes: &Path, identity: &str, bad: Option<&BadMesh>) {
    let dir = meshes.join(identity);
    std::fs::create_dir_all(&dir).unwrap();
    let size = 0.6 + (identity.len() % 5) as f32 * 0.2;
    let neutral = head(size);
    for (k, expression) in rhpipe_stages::release::vocabulary().expressions.iter().enumerate() {
        let mut mesh = neutral.clone();
        for p in &mut mesh.positions {
            if p[1] < -0.2 * size && p[2] > 0.1 * size {
                p[1] -= 0.01 * k as f32 * size;
            }
        }
        mesh.compute_normals();
        let path = dir.join(format!("{expression}.obj"));
        match bad.filter(|_| *expression == "frown") {
            None => write_obj(&mesh, &path).unwrap(),
            Some(BadMesh::Missing) => {}
            Some(BadMesh::Bytes(ext, bytes)) => std::fs::write(path.with_extension(ext), bytes).unwrap(),
            Some(BadMesh::Obj(text)) => std::fs::write(&path, text).unwrap(),
            Some(BadMesh::TruncatedGlb) => {
                let glb = path.with_extension("glb");
                write_glb(&mesh, &glb).unwrap();
                let bytes = std::fs::read(&glb).unwrap();
                std::fs::write(&glb, &bytes[..bytes.len() / 2]).unwrap();
            }
            Some(BadMesh::Scaled(factor)) => {
                mesh.positions.iter_mut().flatten().for_each(|c| *c *= factor);
                write_obj(&mesh, &path).unwrap();
            }
            Some(BadMesh::Shifted(by)) => {
                mesh.positions.iter_mut().for_each(|p| p[0] += by);
                write_obj(&mesh, &path).unwrap();
            }
        }
    }
}

fn run_args(corpus: &Corpus, cache: &Path, stage: &str, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "run".into(),
        "manifest=manifests/reghead-samples.yaml".into(),
        format!("cache={}", cache.display()),
        format!("ingest.root={}", corpus.images.display()),
        format!("import.root={}", corpus.meshes.display()),
        format!("filter.annotations=['{}']", corpus.annotations.display()),
        format!("stage={stage}"),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn as_strs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

/// (identity, code, message) of every rejection of these stages.
fn rejections(cache: &Path, stages: &[&str]) -> Vec<(String, String, String)> {
    let mut out = Vec::new();
    for stage in stages {
        let batches = read_output(cache, stage, true);
        let (ids, codes, messages) =
            (column(&batches, "identity"), column(&batches, "code"), column(&batches, "message"));
        for ((i, c), m) in ids.into_iter().zip(codes).zip(messages) {
            out.push((i.unwrap(), c.unwrap(), m.unwrap()));
        }
    }
    out
}

/// Every Parquet file under the cache, by path relative to it.
fn parquet_files(cache: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    walkdir::WalkDir::new(cache)
        .into_iter()
        .flatten()
        .filter(|e| {
            e.file_type().is_file()
                && e.path().extension().is_some_and(|x| x == "parquet")
                && !e.file_name().to_string_lossy().starts_with(".tmp-")
        })
        .map(|e| (e.path().strip_prefix(cache).unwrap().to_path_buf(), std::fs::read(e.path()).unwrap()))
        .collect()
}

/// Trials of a randomised fault test: `default` in the suite (each run of rhpipe costs
/// ~0.4 s of libtorch start-up), more with the environment variable `name` (e.g. 200 before
/// touching the engine's store).
fn trials(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[test]
fn every_malformed_input_gets_its_code_and_the_rest_completes() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("a/b/c");
    let corpus = write_corpus(&root, true);
    assert!(corpus.expected.len() >= 25, "{} cases", corpus.expected.len());
    let cache = work.path().join("cache");
    let out = rhpipe_ok(&as_strs(&run_args(&corpus, &cache, "align", &[])));
    let got = rejections(&cache, &["ingest", "import", "filter", "align"]);
    for (identity, code) in &corpus.expected {
        let hit = got.iter().find(|(i, c, _)| i == identity && c == code);
        assert!(
            hit.is_some(),
            "{identity}: expected `{code}`; got {:?}",
            got.iter().filter(|(i, _, _)| i == identity).collect::<Vec<_>>()
        );
    }
    // Messages name the file and the cause.
    let message = |code: &str| got.iter().find(|(_, c, _)| c == code).map(|(_, _, m)| m.clone()).unwrap();
    assert!(
        message("too_few_triangles").contains("frown.obj")
            && message("too_few_triangles").contains("import.min_triangles")
    );
    assert!(
        message("extent_mismatch").contains("frown.obj")
            && message("extent_mismatch").contains("align.max_extent_ratio")
    );
    assert!(
        message("alignment_failed").contains("frown.obj")
            && message("alignment_failed").contains("align.min_kept_pairs")
    );
    assert!(
        message("bad_annotation").contains("annotations.csv:")
            && got.iter().any(|(_, c, m)| c == "bad_annotation" && m.contains("unknown verdict `maybe`"))
    );
    assert!(
        got.iter().any(|(_, c, m)| c == "invalid_mesh" && m.contains("not a GLB file")),
        "random bytes in a .glb say so"
    );
    assert!(
        message("oversized_image").contains(".frown.jpg")
            && message("oversized_image").contains("declares 20000 x 20000 pixels"),
        "{}",
        message("oversized_image")
    );
    assert!(
        got.iter().any(|(_, c, m)| c == "invalid_mesh" && m.contains("line 3 (`v` 3)")),
        "a NaN vertex is located as the file counts"
    );
    // Every clean identity made it through align; nothing came from outside import.root.
    let aligned: BTreeSet<String> =
        column(&read_output(&cache, "align", false), "identity").into_iter().flatten().collect();
    for identity in &corpus.clean {
        assert!(aligned.contains(identity), "{identity} did not reach align\n{out}");
    }
    let sources = column(&read_output(&cache, "import", false), "source");
    assert!(
        sources.iter().flatten().all(|s| Path::new(s).starts_with(&corpus.meshes) && !s.contains("..")),
        "read outside import.root"
    );
    assert!(!aligned.iter().any(|i| i.contains("evil")));
}

#[test]
fn a_corrupt_or_truncated_shard_is_shown_and_recomputed_to_the_same_bytes() {
    let work = tempfile::tempdir().unwrap();
    let corpus = write_corpus(work.path(), false);
    let cache = work.path().join("cache");
    let args = run_args(&corpus, &cache, "align", &[]);
    rhpipe_ok(&as_strs(&args));
    let intact = parquet_files(&cache);
    let status_args: Vec<String> = std::iter::once("status".to_string()).chain(args[1..].iter().cloned()).collect();
    let import_part = intact
        .keys()
        .find(|p| p.starts_with(stage_dir(Path::new(""), "import")) && p.ends_with("part-1-of-2.parquet"))
        .unwrap()
        .clone();
    let align_part = intact
        .keys()
        .find(|p| p.starts_with(stage_dir(Path::new(""), "align")) && p.ends_with("part-0-of-2.parquet"))
        .unwrap()
        .clone();

    let mut bytes = intact[&import_part].clone();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x01;
    std::fs::write(cache.join(&import_part), bytes).unwrap();
    let status = rhpipe_ok(&as_strs(&status_args));
    let line = status.lines().find(|l| l.starts_with("import")).unwrap();
    assert!(line.contains("corrupt (shard 1/2") && line.contains("altered"), "{status}");
    rhpipe_ok(&as_strs(&args));
    assert_eq!(parquet_files(&cache), intact);

    let file = std::fs::OpenOptions::new().write(true).open(cache.join(&align_part)).unwrap();
    file.set_len(intact[&align_part].len() as u64 - 100).unwrap();
    let status = rhpipe_ok(&as_strs(&status_args));
    assert!(status.lines().any(|l| l.starts_with("align") && l.contains("truncated")), "{status}");
    rhpipe_ok(&as_strs(&args));
    assert_eq!(parquet_files(&cache), intact);
}

#[test]
fn concurrent_runs_on_one_empty_cache_all_succeed_with_one_runs_outputs() {
    let work = tempfile::tempdir().unwrap();
    let corpus = write_corpus(work.path(), false);
    let reference = work.path().join("reference");
    rhpipe_ok(&as_strs(&run_args(&corpus, &reference, "filter", &["ingest.decode=false"])));
    let expected = parquet_files(&reference);
    for runs in [2, 3] {
        for trial in 0..trials("RHPIPE_RACE_TRIALS", 8) {
            let cache = work.path().join(format!("cache-{runs}-{trial}"));
            let args = run_args(&corpus, &cache, "filter", &["ingest.decode=false", "threads=1"]);
            let children: Vec<std::process::Child> = (0..runs)
                .map(|_| {
                    std::process::Command::new(env!("CARGO_BIN_EXE_rhpipe"))
                        .args(&args)
                        .current_dir(repo_root())
                        .stdout(std::process::Stdio::null())
                        .stderr(std::process::Stdio::piped())
                        .spawn()
                        .unwrap()
                })
                .collect();
            for child in children {
                let out = child.wait_with_output().unwrap();
                assert!(out.status.success(), "{runs} runs, trial {trial}: {}", String::from_utf8_lossy(&out.stderr));
            }
            assert_eq!(parquet_files(&cache), expected, "{runs} runs, trial {trial}");
            std::fs::remove_dir_all(&cache).unwrap();
        }
    }
}

#[test]
fn kill_9_at_seeded_moments_resumes_to_the_uninterrupted_outputs() {
    let work = tempfile::tempdir().unwrap();
    let corpus = write_corpus(work.path(), false);
    let reference = work.path().join("reference");
    // The kill moments are fractions of an uninterrupted run's time: the shorter of two
    // (a load spike beside the first would put most kills after the end).
    let timed = |cache: &Path| {
        let started = std::time::Instant::now();
        rhpipe_ok(&as_strs(&run_args(&corpus, cache, "align", &["shards=4", "threads=1"])));
        started.elapsed()
    };
    let full = timed(&reference).min(timed(&work.path().join("reference-again")));
    let expected = parquet_files(&reference);
    let trials = trials("RHPIPE_KILL_TRIALS", 10);
    let mut state: u64 = 0x9e37_79b9_7f4a_7c15; // the schedule's seed
    let mut killed_mid_run = 0;
    for trial in 0..trials {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let at = full.mul_f64((state % 1000) as f64 / 1000.0);
        let cache = work.path().join(format!("cache-{trial}"));
        let args = run_args(&corpus, &cache, "align", &["shards=4", "threads=1"]);
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rhpipe"))
            .args(&args)
            .current_dir(repo_root())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(at);
        if child.try_wait().unwrap().is_none() {
            killed_mid_run += 1;
        }
        child.kill().unwrap_or(()); // SIGKILL
        child.wait().unwrap();
        rhpipe_ok(&as_strs(&args));
        assert_eq!(parquet_files(&cache), expected, "trial {trial}: killed after {at:?}");
        std::fs::remove_dir_all(&cache).unwrap();
    }
    assert!(killed_mid_run * 2 >= trials, "only {killed_mid_run} of {trials} kills landed during a run");
}
