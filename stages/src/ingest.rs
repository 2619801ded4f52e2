//! Stage `ingest`: expression images of the release, referenced (never copied).
//!
//! Reads either the official WebDataset layout (`data/*.tar` with members
//! `<key>.<expression>.jpg` and `<key>.json`, `metadata/webdataset_samples.jsonl`,
//! `metadata/release_manifest.json`, `checksums/SHA256SUMS`) or a plain folder tree
//! `<root>/<identity>/<expression>.{jpg,png}`. Tar members are read by offset, streaming;
//! nothing is unpacked to disk.
//!
//! Output schema (one row per identity x expression, vocabulary order):
//!
//! | column   | type        | meaning                                                    |
//! |----------|-------------|------------------------------------------------------------|
//! | identity | utf8        | identity name (the per-sample JSON's `identity`, or the folder) |
//! | expression | utf8      | vocabulary expression                                      |
//! | source   | utf8        | the tar shard, or the image file                           |
//! | member   | utf8, null  | tar member name (null for the folder layout)               |
//! | offset   | uint64      | byte offset of the image inside `source` (0 for files)     |
//! | length   | uint64      | image size in bytes                                        |
//! | sha256   | utf8        | SHA-256 of the image bytes                                 |
//! | format   | utf8        | `jpeg` or `png`, from the bytes (not the file name)        |
//! | width, height | uint32, null | pixels (null when `ingest.decode=false`)             |
//! | channels | uint8, null | colour channels of the decoded image                       |

use crate::rejection_codes::RejectionCode as Code;
use crate::release::{self, ImageRef, ReleaseError, ReleaseIndex};
use rayon::prelude::*;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::{Discovery, Item, Rejection, RunContext, ShardContext, ShardOutput, Stage, StageError};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// `ingest:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Dataset root: a WebDataset release folder (holding `data/*.tar`) or a folder tree
    /// `<root>/<identity>/<expression>.<ext>`. Relative to the working directory.
    pub root: PathBuf,
    /// `webdataset`, `folder`, or `auto` (webdataset when `<root>/data` holds `.tar` files).
    pub layout: Layout,
    /// Check each tar against `checksums/SHA256SUMS` (and `release_manifest.json`) when
    /// present; a mismatch rejects every identity of that tar.
    pub verify_checksums: bool,
    /// Decode every image: proves it is valid and records width/height/channels. Off, only
    /// the bytes are hashed and the format sniffed from the header.
    pub decode: bool,
    /// Image file extensions of the folder layout.
    pub extensions: Vec<String>,
}

impl Default for IngestConfig {
    fn default() -> Self {
        IngestConfig {
            root: PathBuf::from("data"),
            layout: Layout::Auto,
            verify_checksums: true,
            decode: true,
            extensions: vec!["jpg".into(), "jpeg".into(), "png".into()],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    Auto,
    Webdataset,
    Folder,
}

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("dataset root {0} does not exist (set ingest.root=...)")]
    MissingRoot(PathBuf),
    #[error(transparent)]
    Release(#[from] ReleaseError),
    #[error("cannot build the output table: {0}")]
    Table(String),
}

#[derive(Default)]
pub struct Ingest {
    /// The layout is scanned once per process (in `discover`) and reused by every shard.
    index: Mutex<Option<(IngestConfig, Arc<ReleaseIndex>)>>,
}

impl Ingest {
    fn index(&self, ctx: &RunContext, config: &IngestConfig) -> Result<Arc<ReleaseIndex>, StageError> {
        let mut cached = self.index.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((cfg, index)) = cached.as_ref() {
            if cfg == config {
                return Ok(index.clone());
            }
        }
        if !config.root.exists() {
            return Err(IngestError::MissingRoot(config.root.clone()).into());
        }
        let index = Arc::new(match resolve_layout(config) {
            Layout::Folder => release::scan_folder(&config.root, &config.extensions, &ctx.vocabulary)?,
            _ => release::scan_release(&config.root, config.verify_checksums, &ctx.vocabulary, |p| {
                ctx.input_sha256(p).map(str::to_string)
            })?,
        });
        *cached = Some((config.clone(), index.clone()));
        Ok(index)
    }
}

fn resolve_layout(config: &IngestConfig) -> Layout {
    match config.layout {
        Layout::Auto if release::tar_shards(&config.root).is_ok_and(|t| !t.is_empty()) => Layout::Webdataset,
        Layout::Auto => Layout::Folder,
        other => other,
    }
}

crate::table_row! {
    /// A row of `ingest`'s table (the module's schema), borrowed from the batch.
    pub struct IngestedImage<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        /// The tar or folder the image came from.
        pub source: &'a str,
        /// The tar member (null for a folder's file).
        pub member: Option<&'a str>,
        pub offset: u64,
        /// Bytes of the image.
        pub length: u64,
        pub sha256: &'a str,
        pub format: &'a str,
        /// Null when decoding is off (`ingest.decode=false`).
        pub width: Option<u32>,
        pub height: Option<u32>,
        pub channels: Option<u8>,
    }
}

impl Stage for Ingest {
    type Config = IngestConfig;
    const NAME: &'static str = "ingest";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &[];
    const GLOBAL_PARAMS: &'static [&'static str] = &["vocabulary"];

    fn output_schema(&self) -> SchemaRef {
        IngestedImage::schema()
    }

    fn input_files(&self, _ctx: &RunContext, config: &IngestConfig) -> Result<Vec<PathBuf>, StageError> {
        if !config.root.exists() {
            return Err(IngestError::MissingRoot(config.root.clone()).into());
        }
        Ok(match resolve_layout(config) {
            Layout::Folder => release::folder_images(&config.root, &config.extensions),
            _ => release::release_files(&config.root)?,
        })
    }

    fn discover(&self, ctx: &RunContext, config: &IngestConfig) -> Result<Option<Discovery>, StageError> {
        let index = self.index(ctx, config)?;
        let items = index.images.iter().map(|(identity, refs)| Item {
            identity: identity.clone(),
            expressions: refs.iter().map(|r| r.expression.clone()).collect(),
        });
        Ok(Some(Discovery { items: items.collect(), rejections: index.rejections.clone() }))
    }

    fn run_shard(&self, ctx: &ShardContext, config: &IngestConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let index = self.index(ctx.run, config)?;
        let per_identity: Vec<(Vec<Row>, Vec<Rejection>)> = items
            .par_iter()
            .map(|item| {
                let refs = index.images.get(&item.identity).map(Vec::as_slice).unwrap_or(&[]);
                let result = ingest_identity(&item.identity, refs, config.decode);
                ctx.tick(1);
                result
            })
            .collect();
        let mut rows = Vec::new();
        let mut rejections = Vec::new();
        for (r, j) in per_identity {
            rows.extend(r);
            rejections.extend(j);
        }
        Ok(ShardOutput { table: rows_table(&rows)?, rejections })
    }
}

struct Row {
    identity: String,
    image: ImageRef,
    sha256: String,
    format: &'static str,
    size: Option<(u32, u32, u8)>,
}

fn ingest_identity(identity: &str, refs: &[ImageRef], decode: bool) -> (Vec<Row>, Vec<Rejection>) {
    let mut rows = Vec::new();
    let mut rejections = Vec::new();
    for image in refs {
        let where_ = describe(image);
        let reject = |code: Code, what: String| {
            Rejection::expression(
                identity,
                &image.expression,
                code,
                format!("{where_}: identity {identity}, expression {}: {what}", image.expression),
            )
            .with_source(where_.clone())
            .whole_identity()
        };
        let bytes = match read_image_bytes(image) {
            Ok(bytes) => bytes,
            Err(e) => {
                rejections.push(reject(Code::UnreadableImage, e.to_string()));
                continue;
            }
        };
        let format = match image::guess_format(&bytes) {
            Ok(image::ImageFormat::Jpeg) => "jpeg",
            Ok(image::ImageFormat::Png) => "png",
            Ok(other) => {
                rejections
                    .push(reject(Code::UnsupportedImage, format!("{other:?} images are not supported (JPEG or PNG)")));
                continue;
            }
            Err(_) => {
                rejections.push(reject(Code::CorruptImage, "not a JPEG or PNG file (unrecognised header)".to_string()));
                continue;
            }
        };
        if format == "jpeg" && !jpeg_is_complete(&bytes) {
            rejections.push(reject(
                Code::CorruptImage,
                "JPEG data ends before its end-of-image marker (truncated file)".to_string(),
            ));
            continue;
        }
        let size = if decode {
            match rhpipe_geometry::images::decode(&bytes) {
                Ok(img) => Some((img.width(), img.height(), img.color().channel_count())),
                Err(e @ rhpipe_geometry::images::ImageError::TooLarge { .. }) => {
                    rejections.push(reject(Code::OversizedImage, e.to_string()));
                    continue;
                }
                Err(e) => {
                    rejections.push(reject(Code::CorruptImage, format!("cannot decode: {e}")));
                    continue;
                }
            }
        } else {
            None
        };
        rows.push(Row {
            identity: identity.to_string(),
            image: image.clone(),
            sha256: hex::encode(Sha256::digest(&bytes)),
            format,
            size,
        });
    }
    (rows, rejections)
}

/// Decoders fill a truncated JPEG with grey and report success, so completeness is checked
/// on the markers: after the last start-of-scan (`FF DA`) there must be an end-of-image
/// (`FF D9`). Inside entropy-coded data `FF` is always followed by `00` or a restart
/// marker, so `FF D9` there can only be the real end.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let Some(last_scan) = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]) else { return false };
    bytes[last_scan..].windows(2).any(|w| w == [0xFF, 0xD9])
}

/// `shard.tar!member`, or the file path.
pub fn describe(image: &ImageRef) -> String {
    match &image.member {
        Some(member) => format!("{}!{member}", image.source.display()),
        None => image.source.display().to_string(),
    }
}

fn read_image_bytes(image: &ImageRef) -> std::io::Result<Vec<u8>> {
    release::read_range(&image.source, image.offset, image.length).map_err(|e| match e.kind() {
        std::io::ErrorKind::UnexpectedEof => std::io::Error::new(e.kind(), format!("{e} (the file is truncated)")),
        _ => e,
    })
}

fn rows_table(rows: &[Row]) -> Result<RecordBatch, IngestError> {
    let sources: Vec<String> = rows.iter().map(|r| r.image.source.display().to_string()).collect();
    let table_rows: Vec<IngestedImage> = rows
        .iter()
        .zip(&sources)
        .map(|(r, source)| IngestedImage {
            identity: &r.identity,
            expression: &r.image.expression,
            source,
            member: r.image.member.as_deref(),
            offset: r.image.offset,
            length: r.image.length,
            sha256: &r.sha256,
            format: r.format,
            width: r.size.map(|s| s.0),
            height: r.size.map(|s| s.1),
            channels: r.size.map(|s| s.2),
        })
        .collect();
    IngestedImage::write(&table_rows).map_err(|e| IngestError::Table(e.to_string()))
}
