//! `ingest` on the real sample release and on broken copies of it. Every broken variant
//! must give a specific rejection and leave the other identities ingested.

mod support;

use std::path::Path;
use support::*;

const ALL: usize = 17;

/// Runs ingest on `root` with a fresh cache; returns the cache dir.
fn ingest(root: &Path, work: &Path, extra: &[&str]) -> std::path::PathBuf {
    let cache = work.join("cache");
    let root_arg = format!("ingest.root={}", root.display());
    let cache_arg = format!("cache={}", cache.display());
    let mut args =
        vec!["run", "manifest=manifests/reghead-samples.yaml", "stage=ingest", root_arg.as_str(), cache_arg.as_str()];
    args.extend_from_slice(extra);
    rhpipe_ok(&args);
    cache
}

fn assert_rejected(cache: &Path, expected: &[(&str, &str)]) {
    let got = rejection_codes(cache);
    let mut want: Vec<(String, String)> = expected.iter().map(|(i, c)| (i.to_string(), c.to_string())).collect();
    want.sort();
    assert_eq!(got, want);
    let rejected_ids: std::collections::BTreeSet<&str> = expected.iter().map(|(i, _)| *i).collect();
    let ingested = ingested_identities(cache);
    assert_eq!(ingested.len(), ALL - rejected_ids.len(), "{ingested:?}");
    assert!(ingested.iter().all(|i| !rejected_ids.contains(i.as_str())));
}

#[test]
fn real_release_in_both_layouts_gives_the_same_images() {
    let work = tempfile::tempdir().unwrap();
    let wds = ingest(&samples().join("webdataset"), &work.path().join("a"), &[]);
    let folder = ingest(&samples().join("images"), &work.path().join("b"), &["ingest.layout=folder"]);
    for cache in [&wds, &folder] {
        assert_eq!(ingested_identities(cache).len(), ALL);
        assert!(rejection_codes(cache).is_empty());
    }
    let rows = |cache: &Path| {
        let batches = read_output(cache, "ingest", false);
        let mut rows: Vec<(String, String, String, String)> = column(&batches, "identity")
            .into_iter()
            .zip(column(&batches, "expression"))
            .zip(column(&batches, "sha256"))
            .zip(column(&batches, "format"))
            .map(|(((i, e), s), f)| (i.unwrap(), e.unwrap(), s.unwrap(), f.unwrap()))
            .collect();
        rows.sort();
        rows
    };
    let (a, b) = (rows(&wds), rows(&folder));
    assert_eq!(a.len(), ALL * 10);
    assert_eq!(a, b, "the two layouts hold the same bytes");
    assert!(a.iter().all(|r| r.3 == "jpeg"));
    // Every image decoded: 512 x 512 RGB (what `file` says of the JPEGs).
    let batches = read_output(&wds, "ingest", false);
    for batch in &batches {
        let width = batch.column_by_name("width").unwrap();
        let width = width.as_any().downcast_ref::<rhpipe_engine::arrow::array::UInt32Array>().unwrap();
        assert!(width.iter().all(|w| w == Some(512)), "{width:?}");
        let channels = batch.column_by_name("channels").unwrap();
        let channels = channels.as_any().downcast_ref::<rhpipe_engine::arrow::array::UInt8Array>().unwrap();
        assert!(channels.iter().all(|c| c == Some(3)), "{channels:?}");
    }
}

#[test]
fn member_offsets_point_at_the_image_bytes() {
    let work = tempfile::tempdir().unwrap();
    let cache = ingest(&samples().join("webdataset"), work.path(), &[]);
    let batches = read_output(&cache, "ingest", false);
    let sources = column(&batches, "source");
    let shas = column(&batches, "sha256");
    let mut row = 0;
    for batch in &batches {
        let offsets = batch.column_by_name("offset").unwrap();
        let offsets = offsets.as_any().downcast_ref::<rhpipe_engine::arrow::array::UInt64Array>().unwrap();
        let lengths = batch.column_by_name("length").unwrap();
        let lengths = lengths.as_any().downcast_ref::<rhpipe_engine::arrow::array::UInt64Array>().unwrap();
        for i in 0..batch.num_rows() {
            let bytes = std::fs::read(sources[row].as_ref().unwrap()).unwrap();
            let (o, l) = (offsets.value(i) as usize, lengths.value(i) as usize);
            use sha2::Digest;
            assert_eq!(hex::encode(sha2::Sha256::digest(&bytes[o..o + l])), *shas[row].as_ref().unwrap());
            row += 1;
        }
    }
}

#[test]
fn truncated_tar_with_checksums_rejects_that_shard() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    write_release(&root, &two_tars());
    let tar = root.join("data/test-000001.tar");
    let len = std::fs::metadata(&tar).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&tar).unwrap().set_len(len / 2).unwrap();
    let cache = ingest(&root, work.path(), &[]);
    let second: Vec<String> = two_tars()[1].iter().map(|s| s.identity.clone()).collect();
    let expected: Vec<(&str, &str)> = second.iter().map(|i| (i.as_str(), "checksum_mismatch")).collect();
    assert_rejected(&cache, &expected);
}

#[test]
fn truncated_tar_without_checksums_keeps_the_samples_before_the_cut() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    let groups = two_tars();
    write_release(&root, &groups);
    let tar = root.join("data/test-000001.tar");
    // Cut inside the 4th sample of the second tar (each sample is 11 members).
    let sample_bytes: u64 =
        groups[1][..3].iter().flat_map(|s| &s.members).map(|(_, b)| 512 + (b.len() as u64).div_ceil(512) * 512).sum();
    std::fs::OpenOptions::new().write(true).open(&tar).unwrap().set_len(sample_bytes + 512 * 40).unwrap();
    let cache = ingest(&root, work.path(), &["ingest.verify_checksums=false"]);
    let expected: Vec<(&str, &str)> = groups[1][3..].iter().map(|s| (s.identity.as_str(), "truncated_tar")).collect();
    assert_rejected(&cache, &expected);
    let messages = column(&read_output(&cache, "ingest", true), "message");
    assert!(messages.iter().flatten().all(|m| m.contains("test-000001.tar")), "{messages:?}");
}

#[test]
fn corrupted_jpeg_rejects_its_identity_naming_the_member() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    let mut groups = two_tars();
    let victim = groups[0][2].identity.clone();
    let (_, bytes) = groups[0][2].members.iter_mut().find(|(m, _)| m.ends_with(".frown.jpg")).unwrap();
    let middle = bytes.len() / 3;
    bytes.truncate(middle); // a JPEG cut short: valid header, broken data
    write_release(&root, &groups);
    let cache = ingest(&root, work.path(), &[]);
    assert_rejected(&cache, &[(victim.as_str(), "corrupt_image")]);
    let rejected = read_output(&cache, "ingest", true);
    assert_eq!(column(&rejected, "expression"), vec![Some("frown".to_string())]);
    let message = column(&rejected, "message")[0].clone().unwrap();
    assert!(message.contains(".frown.jpg") && message.contains(&victim) && message.contains("frown"), "{message}");
}

#[test]
fn image_that_is_not_an_image_is_rejected() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    let mut groups = two_tars();
    let victim = groups[1][1].identity.clone();
    let (_, bytes) = groups[1][1].members.iter_mut().find(|(m, _)| m.ends_with(".halfo_m_o_e.jpg")).unwrap();
    bytes[..16].fill(0);
    write_release(&root, &groups);
    let cache = ingest(&root, work.path(), &["ingest.decode=false"]);
    assert_rejected(&cache, &[(victim.as_str(), "corrupt_image")]);
}

#[test]
fn missing_expression_rejects_the_identity() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    let mut groups = two_tars();
    let victim = groups[1][0].identity.clone();
    groups[1][0].members.retain(|(m, _)| !m.ends_with(".close_m_smile.jpg"));
    resync_json(&mut groups[1][0]);
    write_release(&root, &groups);
    let cache = ingest(&root, work.path(), &[]);
    assert_rejected(&cache, &[(victim.as_str(), "missing_expression")]);
    assert_eq!(column(&read_output(&cache, "ingest", true), "expression"), vec![Some("close_m_smile".to_string())]);
}

#[test]
fn duplicate_member_rejects_the_identity() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    let mut groups = two_tars();
    let victim = groups[0][4].identity.clone();
    let copy = groups[0][4].members[0].clone();
    groups[0][4].members.insert(1, copy);
    write_release(&root, &groups);
    let cache = ingest(&root, work.path(), &[]);
    assert_rejected(&cache, &[(victim.as_str(), "duplicate_member")]);
}

#[test]
fn wrong_checksum_rejects_only_that_shard() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    let groups = two_tars();
    write_release(&root, &groups);
    let sums = std::fs::read_to_string(root.join("checksums/SHA256SUMS")).unwrap();
    let first_line = sums.lines().next().unwrap();
    let wrong = format!("{}{}", "0".repeat(64), &first_line[64..]);
    std::fs::write(root.join("checksums/SHA256SUMS"), sums.replacen(first_line, &wrong, 1)).unwrap();
    let cache = ingest(&root, work.path(), &[]);
    let expected: Vec<(&str, &str)> = groups[0].iter().map(|s| (s.identity.as_str(), "checksum_mismatch")).collect();
    assert_rejected(&cache, &expected);
    // Off, the same shard ingests.
    let again = ingest(&root, &work.path().join("off"), &["ingest.verify_checksums=false"]);
    assert_eq!(ingested_identities(&again).len(), ALL);
}

#[test]
fn key_with_a_dot_is_named_as_such() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    let mut groups = two_tars();
    let sample = &mut groups[1][5];
    let victim = sample.identity.clone();
    let dotted = sample.key.replacen('_', ".", 1); // 00000014_id016 -> 00000014.id016
    for (member, _) in sample.members.iter_mut() {
        *member = member.replacen(&sample.key, &dotted, 1);
    }
    write_release(&root, &groups);
    let cache = ingest(&root, work.path(), &[]);
    let rejected = rejection_codes(&cache);
    assert!(rejected.iter().any(|(_, c)| c == "key_contains_dot"), "{rejected:?}");
    let ingested = ingested_identities(&cache);
    assert_eq!(ingested.len(), ALL - 1);
    assert!(!ingested.contains(&victim));
}

#[test]
fn folder_with_unknown_expression_names_it_and_suggests() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("images");
    for entry in walkdir::WalkDir::new(samples().join("images")).min_depth(1) {
        let entry = entry.unwrap();
        let target = root.join(entry.path().strip_prefix(samples().join("images")).unwrap());
        if entry.file_type().is_dir() {
            std::fs::create_dir_all(&target).unwrap();
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
    // id003: an extra image with an unknown name (rejected, identity kept);
    // id005: `frown` misspelt (unknown expression, and then frown is missing).
    std::fs::copy(root.join("id003/frown.jpg"), root.join("id003/grin.jpg")).unwrap();
    std::fs::rename(root.join("id005/frown.jpg"), root.join("id005/frwn.jpg")).unwrap();
    let cache = ingest(&root, work.path(), &["ingest.layout=folder"]);
    assert_eq!(
        rejection_codes(&cache),
        vec![
            ("id003".to_string(), "unknown_expression".to_string()),
            ("id005".to_string(), "missing_expression".to_string()),
            ("id005".to_string(), "unknown_expression".to_string()),
        ]
    );
    let ingested = ingested_identities(&cache);
    assert_eq!(ingested.len(), ALL - 1);
    assert!(ingested.contains(&"id003".to_string()) && !ingested.contains(&"id005".to_string()));
    let messages = column(&read_output(&cache, "ingest", true), "message");
    assert!(
        messages.iter().flatten().any(|m| m.contains("frwn") && m.contains("did you mean `frown`")),
        "{messages:?}"
    );
}
