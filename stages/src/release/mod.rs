//! The layouts of the RegHead release: the WebDataset tar shards with their metadata and
//! checksums, and the plain per-identity folder tree. Scanning produces a
//! [`ReleaseIndex`]: where every accepted identity's images are, and why the others were
//! rejected. Grouping follows webdataset's `base_plus_ext`: member `dir/name.ext.more`
//! belongs to sample key `dir/name` and field `ext.more`; a sample is a run of consecutive
//! members with the same key.

use crate::rejection_codes::RejectionCode as Code;
use rhpipe_engine::error::did_you_mean;
use rhpipe_engine::{Rejection, Vocabulary};
use serde::Deserialize;
use std::collections::{BTreeMap, BTreeSet};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

mod webdataset;
pub use webdataset::scan_release;

/// The 10-expression vocabulary of the RegHead release, whose neutral reference is
/// `open_m_open_e`: the default `vocabulary:` (`crate::registry`).
pub fn vocabulary() -> Vocabulary {
    let expressions = [
        "open_m_open_e",
        "halfo_m_o_e",
        "close_m_o_e",
        "close_m_halfo_e",
        "close_m_0_25o_e",
        "close_m_0_75o_e",
        "close_m_close_e",
        "close_m_smile",
        "raise_eyebrows",
        "frown",
    ];
    Vocabulary {
        expressions: expressions.iter().map(|s| s.to_string()).collect(),
        neutral: "open_m_open_e".to_string(),
    }
}

#[derive(Debug, Default)]
pub struct ReleaseIndex {
    /// Accepted identities, each with one image per vocabulary expression, in vocabulary order.
    pub images: BTreeMap<String, Vec<ImageRef>>,
    pub rejections: Vec<Rejection>,
}

const SAMPLES_JSONL: &str = "metadata/webdataset_samples.jsonl";
const RELEASE_MANIFEST: &str = "metadata/release_manifest.json";
const SHA256SUMS: &str = "checksums/SHA256SUMS";

/// A release layout that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ReleaseError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Where one expression image is.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageRef {
    pub expression: String,
    pub source: PathBuf,
    pub member: Option<String>,
    pub offset: u64,
    pub length: u64,
}

/// `<root>/data/*.tar`, sorted by name.
pub fn tar_shards(root: &Path) -> Result<Vec<PathBuf>, ReleaseError> {
    let dir = root.join("data");
    let entries = std::fs::read_dir(&dir).map_err(|source| ReleaseError::Io { path: dir.clone(), source })?;
    let mut tars: Vec<PathBuf> =
        entries.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "tar")).collect();
    tars.sort();
    Ok(tars)
}

/// Every file of a release the outputs depend on.
pub fn release_files(root: &Path) -> Result<Vec<PathBuf>, ReleaseError> {
    let mut files = tar_shards(root)?;
    files.extend([SAMPLES_JSONL, RELEASE_MANIFEST, SHA256SUMS].iter().map(|f| root.join(f)).filter(|p| p.is_file()));
    Ok(files)
}

/// Image files of the folder layout (`<root>/<identity>/<expression>.<ext>`), sorted.
pub fn folder_images(root: &Path, extensions: &[String]) -> Vec<PathBuf> {
    walkdir::WalkDir::new(root)
        .min_depth(2)
        .max_depth(2)
        .sort_by_file_name()
        .into_iter()
        .flatten()
        .filter(|e| e.file_type().is_file() && has_extension(e.path(), extensions))
        .map(|e| e.into_path())
        .collect()
}

fn has_extension(path: &Path, extensions: &[String]) -> bool {
    path.extension().and_then(|e| e.to_str()).is_some_and(|e| extensions.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

pub fn scan_folder(root: &Path, extensions: &[String], vocabulary: &Vocabulary) -> Result<ReleaseIndex, ReleaseError> {
    let mut by_identity: BTreeMap<String, Vec<(String, PathBuf)>> = BTreeMap::new();
    for path in folder_images(root, extensions) {
        let identity =
            path.parent().and_then(|p| p.file_name()).map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let stem = path.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        by_identity.entry(identity).or_default().push((stem, path));
    }
    let mut index = ReleaseIndex::default();
    for (identity, files) in by_identity {
        let mut found: BTreeMap<String, PathBuf> = BTreeMap::new();
        let mut rejections = Vec::new();
        for (stem, path) in files {
            let shown = path.display().to_string();
            if !vocabulary.contains(&stem) {
                rejections.push(unknown_expression(&identity, &stem, &shown, vocabulary));
            } else if let Some(first) = found.get(&stem) {
                rejections.push(
                    Rejection::expression(
                        &identity,
                        &stem,
                        Code::DuplicateImage,
                        format!("{shown}: identity {identity}, expression {stem}: a second image for the expression (first: {})", first.display()),
                    )
                    .with_source(&shown)
                    .whole_identity(),
                );
            } else {
                found.insert(stem, path);
            }
        }
        let images: Vec<ImageRef> = vocabulary
            .expressions
            .iter()
            .filter_map(|e| {
                let path = found.get(e)?;
                let length = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
                Some(ImageRef { expression: e.clone(), source: path.clone(), member: None, offset: 0, length })
            })
            .collect();
        let folder = root.join(&identity).display().to_string();
        rejections.extend(missing_expressions(&identity, &folder, &found.keys().cloned().collect(), vocabulary));
        index.accept(identity, images, rejections, &folder);
    }
    Ok(index)
}

impl ReleaseIndex {
    /// Records one identity's outcome; `source` names where the identity came from.
    fn accept(&mut self, identity: String, images: Vec<ImageRef>, mut rejections: Vec<Rejection>, source: &str) {
        // The identity becomes a path part downstream (meshes, sheets, exports).
        if let Err(why) = rhpipe_engine::names::check_name(&identity) {
            rejections.push(
                Rejection::identity(
                    &identity,
                    Code::UnsafeName,
                    format!("{source}: identity {identity:?} is not a safe name: {why}"),
                )
                .with_source(source),
            );
        }
        let accepted = !rejections.iter().any(|r| r.whole_identity);
        self.rejections.extend(rejections);
        if accepted {
            self.images.insert(identity, images);
        }
    }
}

fn unknown_expression(identity: &str, name: &str, shown: &str, vocabulary: &Vocabulary) -> Rejection {
    let hint = did_you_mean(name, vocabulary.expressions.iter().map(String::as_str))
        .map(|s| format!(" (did you mean `{s}`?)"))
        .unwrap_or_default();
    Rejection::expression(
        identity,
        name,
        Code::UnknownExpression,
        format!("{shown}: identity {identity}: `{name}` is not in vocabulary.expressions{hint}; the image is ignored"),
    )
    .with_source(shown)
}

fn missing_expressions(
    identity: &str,
    shown: &str,
    present: &BTreeSet<String>,
    vocabulary: &Vocabulary,
) -> Vec<Rejection> {
    vocabulary
        .expressions
        .iter()
        .filter(|e| !present.contains(*e))
        .map(|e| {
            Rejection::expression(
                identity,
                e,
                Code::MissingExpression,
                format!("{shown}: identity {identity} has no image for expression {e}"),
            )
            .with_source(shown)
            .whole_identity()
        })
        .collect()
}

/// `length` bytes of `path` from `offset` (a tar member, or a whole image file).
pub fn read_range(path: &Path, offset: u64, length: u64) -> std::io::Result<Vec<u8>> {
    let mut file = std::fs::File::open(path)?;
    // The range comes from an index (the catalog's): checked against the file as it is now
    // before anything is allocated for it.
    let file_len = file.metadata()?.len();
    if offset.checked_add(length).is_none_or(|end| end > file_len) {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            format!("bytes {offset}..{} asked of a {file_len}-byte file", offset.saturating_add(length)),
        ));
    }
    file.seek(SeekFrom::Start(offset))?;
    let mut bytes = vec![0u8; usize::try_from(length).map_err(std::io::Error::other)?];
    file.read_exact(&mut bytes)?;
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_range_beyond_the_file_is_refused_before_it_is_allocated() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ten.bin");
        std::fs::write(&path, [7u8; 10]).unwrap();
        assert_eq!(read_range(&path, 2, 8).unwrap(), vec![7u8; 8]);
        // A terabyte asked of a ten-byte file: were it allocated first, the process would abort.
        let err = read_range(&path, 0, 1 << 40).unwrap_err();
        assert_eq!(err.kind(), std::io::ErrorKind::UnexpectedEof);
        assert!(err.to_string().contains("of a 10-byte file"), "{err}");
        assert!(read_range(&path, u64::MAX, 2).is_err());
    }
}
