//! Fuzz target of the WebDataset reader (property test, bounded; `PROPTEST_CASES` raises the
//! count): a release whose tar is flipped, truncated or replaced by random bytes scans to an
//! index plus rejections — never a panic — and every accepted identity is a safe name with
//! vocabulary expressions only.

use proptest::prelude::*;
use rhpipe_engine::Vocabulary;
use rhpipe_stages::release::scan_release;
use std::path::Path;

/// A small valid release: two samples, JSON and two images each.
fn write_tar(path: &Path) {
    let mut builder = tar::Builder::new(std::fs::File::create(path).unwrap());
    for (key, identity) in [("00000000_id000", "id000"), ("00000001_id001", "id001")] {
        let json = format!(
            "{{\"identity\": \"{identity}\", \"sample_key\": \"{key}\", \"num_expressions\": 2, \"expressions\": [{{\"expression\": \"a\", \"field\": \"a.png\"}}, {{\"expression\": \"b\", \"field\": \"b.png\"}}]}}"
        );
        for (name, bytes) in [
            (format!("{key}.a.png"), b"\x89PNG\r\n\x1a\n....".to_vec()),
            (format!("{key}.b.png"), b"\x89PNG\r\n\x1a\n....".to_vec()),
            (format!("{key}.json"), json.into_bytes()),
        ] {
            let mut header = tar::Header::new_gnu();
            header.set_size(bytes.len() as u64);
            header.set_mode(0o644);
            header.set_cksum();
            builder.append_data(&mut header, name, bytes.as_slice()).unwrap();
        }
    }
    builder.finish().unwrap();
}

#[path = "../../pipeline/engine/tests/common/fixed_seed.rs"]
mod common;
use common::fixed_seed;

proptest! {
    #![proptest_config(fixed_seed(256))]

    #[test]
    fn webdataset_reader_never_panics(flips in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..12), cut in prop::option::of(any::<prop::sample::Index>()), random in prop::option::of(prop::collection::vec(any::<u8>(), 0..2048))) {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("data")).unwrap();
        let tar = dir.path().join("data/test-000000.tar");
        write_tar(&tar);
        let mut bytes = std::fs::read(&tar).unwrap();
        for (at, value) in &flips {
            let i = at.index(bytes.len());
            bytes[i] ^= value;
        }
        if let Some(cut) = cut {
            bytes.truncate(cut.index(bytes.len()));
        }
        if let Some(random) = random {
            bytes = random;
        }
        std::fs::write(&tar, &bytes).unwrap();
        let vocabulary = Vocabulary { expressions: vec!["a".into(), "b".into()], neutral: "a".into() };
        if let Ok(index) = scan_release(dir.path(), true, &vocabulary, |_| None) {
            for (identity, images) in &index.images {
                prop_assert!(rhpipe_engine::names::check_name(identity).is_ok(), "{identity:?}");
                prop_assert!(images.iter().all(|i| vocabulary.contains(&i.expression)));
            }
        }
    }
}
