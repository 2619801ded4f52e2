//! Stage `segment`: 2D semantic masks (eye, mouth) of every aligned mesh from the 15
//! near-frontal views of the protocol, for `voxelize` to unproject.
//!
//! Mask providers (`segment.provider`):
//! - `labels`: render the mesh's own semantic labels (exact; the fixture's path);
//! - `files`: PNG masks a 2D segmenter (the paper used SAM3) wrote at
//!   `<segment.masks>/<identity>/<expression>/<view>_<region>.png` (non-zero = inside);
//! - `command`: write the renders to `<work>/<identity>/<expression>/<view>.png`, run
//!   `segment.command` (with `{input}` and `{output}` replaced by those folders) under a
//!   timeout, then read the masks it wrote under `{output}` as for `files`.
//!
//! Output schema (one row per identity x expression x view x region):
//!
//! | column | type | meaning |
//! |---|---|---|
//! | identity, expression | utf8 | the item |
//! | view | utf8 | view name, `yaw+20_pitch-15` |
//! | region | utf8 | `eye` or `mouth` |
//! | yaw_deg, pitch_deg | float32 | the orbit camera (radius 2, vertical fov 40 degrees) |
//! | width, height | uint32 | mask size |
//! | mask | binary | bit-packed, row-major from the top-left pixel, least significant bit first, `ceil(w*h/8)` bytes |
//! | pixels | uint32 | pixels inside the mask |

use crate::align::Align;
use crate::mesh_rows::MESH;
use crate::rejection_codes::RejectionCode as Code;
use crate::table;
use rayon::prelude::*;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::{Item, Rejection, ShardContext, ShardOutput, Stage, StageError};
use rhpipe_geometry::{encode, Camera, ViewSet};
use rhpipe_render::Device;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The regions and the mesh label each stands for (the fixture's convention).
pub const REGIONS: [(&str, u8); 2] = [("eye", 1), ("mouth", 2)];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    Labels,
    Files,
    Command,
}

/// `segment:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegmentConfig {
    /// Where the eye and mouth masks come from: `labels` (rendered from the meshes' labels),
    /// `files` (PNGs per view under `masks`) or `command` (a segmenter run per item).
    pub provider: Provider,
    /// Side of the renders and masks, pixels.
    pub image_size: u32,
    /// `files`: root of the mask PNGs.
    pub masks: PathBuf,
    /// `command`: the command line (run by `sh -c`), with `{input}` and `{output}`.
    pub command: String,
    /// `command`: seconds before the command is killed.
    pub timeout_s: f64,
    /// `command`: where renders and masks go (a folder per run under it).
    pub work_dir: PathBuf,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        SegmentConfig {
            provider: Provider::Labels,
            image_size: 256,
            masks: PathBuf::from("masks"),
            command: String::new(),
            timeout_s: 600.0,
            work_dir: PathBuf::from(".rhpipe/segment-work"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    #[error("Embree: {0}")]
    Embree(#[from] rhpipe_render::EmbreeError),
}

pub struct Segment;

crate::table_row! {
    /// A row of `segment`'s table (the module's schema), borrowed from the batch.
    pub struct RegionMask<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub view: &'a str,
        /// One of [`REGIONS`].
        pub region: &'a str,
        pub yaw_deg: f32,
        pub pitch_deg: f32,
        pub width: u32,
        pub height: u32,
        /// Bit-packed, row-major ([`unpack_bits`]).
        pub mask: &'a [u8],
        pub pixels: u32,
    }
}

pub fn pack_bits(mask: &[bool]) -> Vec<u8> {
    let mut out = vec![0u8; mask.len().div_ceil(8)];
    for (i, &m) in mask.iter().enumerate() {
        if m {
            out[i / 8] |= 1 << (i % 8);
        }
    }
    out
}

pub fn unpack_bits(bytes: &[u8], n: usize) -> Vec<bool> {
    (0..n).map(|i| bytes.get(i / 8).is_some_and(|b| b >> (i % 8) & 1 == 1)).collect()
}

struct Row {
    identity: String,
    expression: String,
    camera: (String, f32, f32),
    region: &'static str,
    size: u32,
    /// Bit-packed as it is written ([`pack_bits`]): a shard's masks, held until its table
    /// is built, take an eighth of their `bool`s.
    mask: Vec<u8>,
    /// Pixels inside the mask.
    pixels: u32,
}

/// Why a mask file was refused.
#[derive(Debug, thiserror::Error)]
enum MaskError {
    /// Unreadable or undecodable (the message names the file).
    #[error("{0}")]
    Unreadable(String),
    #[error("{path}: {width}x{height} but the views are {size}x{size}")]
    Size { path: String, width: u32, height: u32, size: u32 },
}

fn read_mask(path: &Path, size: u32) -> Result<Vec<bool>, MaskError> {
    let img = rhpipe_geometry::images::open(path).map_err(MaskError::Unreadable)?.to_luma8();
    if img.dimensions() != (size, size) {
        let (width, height) = img.dimensions();
        return Err(MaskError::Size { path: path.display().to_string(), width, height, size });
    }
    Ok(img.pixels().map(|p| p.0[0] > 0).collect())
}

/// Why the external segmenter gave no masks.
#[derive(Debug, thiserror::Error)]
enum SegmenterError {
    #[error("segment.provider=command but segment.command is empty")]
    NoCommand,
    #[error("cannot start `{line}`: {source}")]
    Start { line: String, source: std::io::Error },
    #[error("`{line}` failed ({status}): {stderr_tail}")]
    Failed { line: String, status: std::process::ExitStatus, stderr_tail: String },
    #[error("`{line}` did not finish within segment.timeout_s={timeout_s}s; killed")]
    TimedOut { line: String, timeout_s: f64 },
    #[error("waiting for `{line}`: {source}")]
    Wait { line: String, source: std::io::Error },
}

/// Runs the external segmenter with a timeout.
fn run_command(config: &SegmentConfig, input: &Path, output: &Path) -> Result<(), SegmenterError> {
    let line = config
        .command
        .replace("{input}", &input.display().to_string())
        .replace("{output}", &output.display().to_string());
    if line.trim().is_empty() {
        return Err(SegmenterError::NoCommand);
    }
    let mut child = std::process::Command::new("sh")
        .arg("-c")
        .arg(&line)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .map_err(|source| SegmenterError::Start { line: line.clone(), source })?;
    let deadline = Instant::now() + Duration::from_secs_f64(config.timeout_s.max(0.01));
    loop {
        match child.try_wait() {
            Ok(Some(status)) if status.success() => return Ok(()),
            Ok(Some(status)) => {
                let mut stderr = String::new();
                if let Some(mut pipe) = child.stderr.take() {
                    let _ = std::io::Read::read_to_string(&mut pipe, &mut stderr);
                }
                let stderr_tail: String =
                    stderr.lines().rev().take(5).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join(" | ");
                return Err(SegmenterError::Failed { line, status, stderr_tail });
            }
            Ok(None) if Instant::now() > deadline => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(SegmenterError::TimedOut { line, timeout_s: config.timeout_s });
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(source) => return Err(SegmenterError::Wait { line, source }),
        }
    }
}

fn segment_expression(
    config: &SegmentConfig,
    device: &Device,
    cameras: &[(Camera, f32, f32)],
    identity: &str,
    expression: &str,
    bytes: &[u8],
) -> Result<Vec<Row>, Rejection> {
    let reject = |code: Code, message: String| {
        Rejection::expression(
            identity,
            expression,
            code,
            format!("identity {identity}, expression {expression}: {message}"),
        )
        .whole_identity()
    };
    let mesh = encode::decode(bytes).map_err(|e| reject(Code::CorruptMeshRow, e.to_string()))?;
    let scene = device.scene(&mesh).map_err(|e| reject(Code::RenderError, e.to_string()))?;
    let mut rows = Vec::new();
    let mut push = |camera: &(Camera, f32, f32), region: &'static str, mask: Vec<bool>| {
        let pixels = mask.iter().filter(|m| **m).count() as u32;
        rows.push(Row {
            identity: identity.into(),
            expression: expression.into(),
            camera: (camera.0.name.clone(), camera.1, camera.2),
            region,
            size: config.image_size,
            mask: pack_bits(&mask),
            pixels,
        });
    };
    match config.provider {
        Provider::Labels => {
            for camera in cameras {
                let frame = rhpipe_render::render(&scene, &mesh, &camera.0);
                for (region, label) in REGIONS {
                    push(camera, region, frame.hit.iter().zip(&frame.label).map(|(h, l)| *h && *l == label).collect());
                }
            }
        }
        Provider::Files | Provider::Command => {
            let root = if config.provider == Provider::Files {
                config.masks.clone()
            } else {
                let run = config.work_dir.join(format!("{identity}-{expression}-{}", std::process::id()));
                let (input, output) = (run.join("renders"), run.join("masks"));
                let folder = input.join(identity).join(expression);
                std::fs::create_dir_all(&folder)
                    .and_then(|_| std::fs::create_dir_all(&output))
                    .map_err(|e| reject(Code::SegmenterFailed, format!("{}: {e}", run.display())))?;
                for camera in cameras {
                    let frame = rhpipe_render::render(&scene, &mesh, &camera.0);
                    let path = folder.join(format!("{}.png", camera.0.name));
                    let rgb: Vec<u8> = frame.rgb.iter().flat_map(|c| c.map(|x| (x * 255.0).round() as u8)).collect();
                    image::save_buffer(&path, &rgb, frame.width, frame.height, image::ColorType::Rgb8)
                        .map_err(|e| reject(Code::SegmenterFailed, format!("{}: {e}", path.display())))?;
                }
                run_command(config, &input, &output).map_err(|e| reject(Code::SegmenterFailed, e.to_string()))?;
                output
            };
            for camera in cameras {
                for (region, _) in REGIONS {
                    let path = root.join(identity).join(expression).join(format!("{}_{region}.png", camera.0.name));
                    if !path.is_file() {
                        let code = if config.provider == Provider::Command {
                            Code::SegmenterWroteNothing
                        } else {
                            Code::MissingMask
                        };
                        return Err(reject(code, format!("no mask at {}", path.display()))
                            .with_source(path.display().to_string()));
                    }
                    let mask = read_mask(&path, config.image_size)
                        .map_err(|e| reject(Code::BadMask, e.to_string()).with_source(path.display().to_string()))?;
                    push(camera, region, mask);
                }
            }
        }
    }
    Ok(rows)
}

impl Stage for Segment {
    type Config = SegmentConfig;
    const NAME: &'static str = "segment";
    const CODE_VERSION: u32 = 1;
    const UPSTREAM: &'static [&'static str] = &[Align::NAME];
    /// The meshes are read one at a time, when worked on (`crate::mesh_rows`).
    const UPSTREAM_STREAMED: &'static [(&'static str, &'static str)] = &[(Align::NAME, MESH)];

    fn output_schema(&self) -> SchemaRef {
        RegionMask::schema()
    }

    fn input_files(
        &self,
        _ctx: &rhpipe_engine::RunContext,
        config: &SegmentConfig,
    ) -> Result<Vec<PathBuf>, StageError> {
        Ok(match config.provider {
            Provider::Files => walkdir::WalkDir::new(&config.masks)
                .sort_by_file_name()
                .into_iter()
                .flatten()
                .filter(|e| e.file_type().is_file())
                .map(|e| e.into_path())
                .collect(),
            _ => Vec::new(),
        })
    }

    fn run_shard(&self, ctx: &ShardContext, config: &SegmentConfig, items: &[Item]) -> Result<ShardOutput, StageError> {
        let device = Device::new("verbose=0").map_err(SegmentError::from)?;
        let cameras: Vec<(Camera, f32, f32)> = ViewSet::Segmentation
            .angles()
            .into_iter()
            .zip(ViewSet::Segmentation.cameras(config.image_size, config.image_size))
            .map(|((yaw, pitch), camera)| (camera, yaw, pitch))
            .collect();
        let meshes = crate::mesh_rows::by_item(ctx.upstream(Align::NAME)?, Some(ctx.streamed(Align::NAME, MESH)?))?;
        let results: Vec<Vec<Result<Vec<Row>, Rejection>>> = items
            .par_iter()
            .map(|item| {
                let out = item
                    .expressions
                    .iter()
                    .map(|e| match meshes.get(&(item.identity.as_str(), e.as_str())) {
                        Some(mesh) => match mesh.bytes() {
                            Ok(bytes) => segment_expression(config, &device, &cameras, &item.identity, e, &bytes),
                            Err(m) => Err(Rejection::expression(
                                &item.identity,
                                e,
                                Code::CorruptMeshRow,
                                format!("identity {}, expression {e}: {m}", item.identity),
                            )
                            .whole_identity()),
                        },
                        None => Err(Rejection::expression(
                            &item.identity,
                            e,
                            Code::MissingMesh,
                            format!("identity {}, expression {e}: no aligned mesh", item.identity),
                        )
                        .whole_identity()),
                    })
                    .collect();
                ctx.tick(1);
                out
            })
            .collect();
        let (rows, rejections) = table::split_outcomes(results.into_iter().flatten());
        let table_rows: Vec<RegionMask> = rows
            .iter()
            .map(|r| RegionMask {
                identity: &r.identity,
                expression: &r.expression,
                view: &r.camera.0,
                region: r.region,
                yaw_deg: r.camera.1,
                pitch_deg: r.camera.2,
                width: r.size,
                height: r.size,
                mask: &r.mask,
                pixels: r.pixels,
            })
            .collect();
        Ok(ShardOutput { table: RegionMask::write(&table_rows)?, rejections })
    }
}
