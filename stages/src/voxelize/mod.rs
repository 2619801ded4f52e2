//! Stage `voxelize`: every aligned mesh as TRELLIS-style voxel tokens — the occupied voxels
//! of the 64^3 grid over [-0.5, 0.5]^3 (exact triangle/box test, `rhpipe_geometry::voxel`),
//! an 8-channel feature per voxel, and one segmentation channel per region (eye, then
//! mouth) unprojected from the `segment` masks.
//!
//! Features (`voxelize.features`):
//! - `geometry` (built in): from the (voxel, triangle) pairs of the exact test, each
//!   triangle weighted by its area shared equally among the voxels it touches:
//!   0 `density` surface area in the voxel / voxel face area; 1-3 `normal_x/y/z` the
//!   area-weighted mean normal (unit); 4-6 `albedo_r/g/b` the mean base colour (vertex
//!   colours, or the texture at the triangle centroid); 7 `offset` the signed distance of
//!   the surface from the voxel centre along that normal, in voxels. Together they say how
//!   much surface there is, which way it faces, what it looks like and where in the voxel
//!   it sits — what a matcher needs and the TRELLIS latent is not available to give.
//! - `latent`: a TRELLIS latent per mesh the user computed, read from
//!   `<voxelize.latent_root>/<identity>/<expression>.npz` or `.npy`: the `.npz` is the
//!   structured latent (SLAT) that TRELLIS's `dataset_toolkits/encode_latent.py` writes —
//!   `feats` float32 (N, 8) at `coords` uint8 (N, 3) of the 64^3 grid, compressed or not —
//!   read at each occupied voxel (zero where the SLAT has no coordinate); a `.npy` is float32,
//!   C order, (8, 16, 16, 16) (the occupancy-only sparse-structure latent `ss_latent`, sampled
//!   trilinearly at the voxel centres) or (8, 64, 64, 64). Anything else is rejected with the
//!   shape, dtype or coordinate found. A latent's channels have no fixed meaning: `register`
//!   matches on them only when `register.feature_channels` names them.
//!
//! Segmentation: each occupied voxel centre is projected into each view; where it is
//! visible (its depth is at most one voxel behind the rendered first-hit depth) it takes
//! the mask value, and the channel is the mean over those views (0 if none).
//! `unproject_visibility=false` averages over every view the centre projects into, as
//! TRELLIS's feature unprojection does.
//!
//! Output schema (one row per identity x expression):
//!
//! | column | type | meaning |
//! |---|---|---|
//! | identity, expression | utf8 | the item |
//! | feature_source | utf8 | `geometry` or `latent` |
//! | channels | utf8 | the feature channel names, comma-separated |
//! | count | uint32 | occupied voxels N |
//! | voxels | list<uint32> | their linear indices `i + 64 j + 4096 k`, ascending (centre `(idx + 0.5)/64 - 0.5`) |
//! | features | list<float32> | N x 8, row-major (voxel by voxel) |
//! | seg | list<float32> | N x 2, row-major: eye, mouth |
//!
//! `rhpipe_geometry::voxel::VoxelField` samples `features` (or `seg`) trilinearly anywhere.

use crate::align::Align;
use crate::mesh_rows::MESH;
use crate::rejection_codes::RejectionCode as Code;
use crate::segment::unpack_bits;
use crate::segment::Segment;
use crate::table;
use rayon::prelude::*;
use rhpipe_engine::arrow::datatypes::SchemaRef;
use rhpipe_engine::arrow::record_batch::RecordBatch;
use rhpipe_engine::{Item, Rejection, ShardContext, ShardOutput, Stage, StageError};
use rhpipe_geometry::mesh::{cross, dot, normalize, sub};
use rhpipe_geometry::voxel::{centre, voxelize, VOXEL};
use rhpipe_geometry::{Camera, Mesh};
use rhpipe_render::Device;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

mod latent;
use latent::latent_features;
pub use latent::{read_npy_f32, read_slat_npz};

pub const GEOMETRY_CHANNELS: [&str; 8] =
    ["density", "normal_x", "normal_y", "normal_z", "albedo_r", "albedo_g", "albedo_b", "offset"];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Features {
    Geometry,
    Latent,
}

/// `voxelize:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VoxelizeConfig {
    /// The 8 channels per voxel: `geometry` (computed from the mesh) or `latent` (a TRELLIS
    /// latent read from `latent_root`).
    pub features: Features,
    /// `latent`: root of the `.npy` latents.
    pub latent_root: PathBuf,
    /// Occlusion-tested unprojection (off: TRELLIS's all-view mean).
    pub unproject_visibility: bool,
}

impl Default for VoxelizeConfig {
    fn default() -> Self {
        VoxelizeConfig {
            features: Features::Geometry,
            latent_root: PathBuf::from("latents"),
            unproject_visibility: true,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum VoxelizeError {
    #[error("Embree: {0}")]
    Embree(#[from] rhpipe_render::EmbreeError),
}

pub struct Voxelize;

crate::table_row! {
    /// A row of `voxelize`'s table (the module's schema), borrowed from the batch.
    pub struct VoxelRow<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        /// `geometry` or `latent`.
        pub feature_source: &'a str,
        /// The feature channel names, comma-separated.
        pub channels: &'a str,
        /// Occupied voxels N.
        pub count: u32,
        /// Occupied voxel indices `i + 64 j + 4096 k`, ascending.
        pub voxels: &'a [u32],
        /// 8 features per voxel.
        pub features: &'a [f32],
        /// 2 region probabilities per voxel (`segment::REGIONS` order).
        pub seg: &'a [f32],
    }
}

crate::table_row! {
    /// An expression's occupied voxels and their segmentation (eye, mouth), without the
    /// features: a consumer loads [`REGION_COLUMNS`] only.
    pub struct RegionRow<'a> projects VoxelRow<'a> {
        pub identity: &'a str,
        pub expression: &'a str,
        pub voxels: &'a [u32],
        pub seg: &'a [f32],
    }
}

/// The columns [`RegionRow`] reads.
pub const REGION_COLUMNS: &[&str] = RegionRow::COLUMNS;

/// Occupied voxels and their 8 geometry features.
pub fn geometry_features(mesh: &Mesh) -> (Vec<u32>, Vec<f32>) {
    let pairs = voxelize(&mesh.positions, &mesh.triangles);
    let mut touches = vec![0u32; mesh.triangles.len()];
    pairs.iter().for_each(|(_, t)| touches[*t as usize] += 1);
    let face: Vec<(f64, [f32; 3], [f32; 3], [f32; 3])> = mesh
        .triangles
        .iter()
        .map(|tri| {
            let [a, b, c] = tri.map(|v| mesh.positions[v as usize]);
            let n = cross(sub(b, a), sub(c, a));
            let centroid = [(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0, (a[2] + b[2] + c[2]) / 3.0];
            let albedo = match (&mesh.texture, &mesh.uvs, &mesh.colors) {
                (Some(t), Some(uv), _) => {
                    let u = tri.map(|v| uv[v as usize]);
                    t.sample([(u[0][0] + u[1][0] + u[2][0]) / 3.0, (u[0][1] + u[1][1] + u[2][1]) / 3.0])
                }
                (_, _, Some(col)) => {
                    let k = tri.map(|v| col[v as usize]);
                    [0, 1, 2].map(|i| (k[0][i] + k[1][i] + k[2][i]) / 3.0)
                }
                _ => rhpipe_render::UNTEXTURED_ALBEDO,
            };
            (0.5 * f64::from(dot(n, n).sqrt()), normalize(n), centroid, albedo)
        })
        .collect();
    let mut voxels = Vec::new();
    let mut features = Vec::new();
    let mut i = 0;
    while i < pairs.len() {
        let voxel = pairs[i].0;
        let c = centre(voxel);
        let (mut area, mut n, mut rgb, mut off) = (0.0f64, [0.0f64; 3], [0.0f64; 3], 0.0f64);
        while i < pairs.len() && pairs[i].0 == voxel {
            let t = pairs[i].1 as usize;
            let (a, normal, centroid, albedo) = face[t];
            let w = a / f64::from(touches[t].max(1));
            area += w;
            for k in 0..3 {
                n[k] += w * f64::from(normal[k]);
                rgb[k] += w * f64::from(albedo[k]);
            }
            off += w * f64::from(dot(normal, sub(centroid, c)));
            i += 1;
        }
        let norm_n = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-30);
        let area_safe = area.max(1e-30);
        voxels.push(voxel);
        features.extend([
            (area / (VOXEL * VOXEL)) as f32,
            (n[0] / norm_n) as f32,
            (n[1] / norm_n) as f32,
            (n[2] / norm_n) as f32,
            (rgb[0] / area_safe) as f32,
            (rgb[1] / area_safe) as f32,
            (rgb[2] / area_safe) as f32,
            (off / area_safe / VOXEL) as f32,
        ]);
    }
    (voxels, features)
}

/// One segmentation view: its camera and, per region (eye, mouth), the mask.
pub struct View {
    pub camera: Camera,
    pub masks: Vec<Vec<bool>>,
}

/// Unprojects the masks of every view into the voxels: per region the mean mask value over
/// the views where the voxel centre is visible (or, without visibility, projects).
pub fn unproject(
    device: &Device,
    mesh: &Mesh,
    voxels: &[u32],
    views: &[View],
    visibility: bool,
) -> Result<Vec<f32>, rhpipe_render::EmbreeError> {
    let scene = device.scene(mesh)?;
    let regions = views.first().map(|v| v.masks.len()).unwrap_or(0);
    let mut sums = vec![0.0f32; voxels.len() * regions];
    let mut seen = vec![0u32; voxels.len()];
    for view in views {
        let depth = if visibility { Some(rhpipe_render::render(&scene, mesh, &view.camera).depth) } else { None };
        let (w, h) = (view.camera.width as usize, view.camera.height as usize);
        for (row, &v) in voxels.iter().enumerate() {
            let Some((px, d)) = view.camera.project(centre(v)) else { continue };
            let (x, y) = (px[0].floor(), px[1].floor());
            if x < 0.0 || y < 0.0 || x as usize >= w || y as usize >= h {
                continue;
            }
            let pixel = y as usize * w + x as usize;
            if let Some(depth) = &depth {
                if !(depth[pixel].is_finite() && d <= depth[pixel] + VOXEL as f32) {
                    continue;
                }
            }
            seen[row] += 1;
            for r in 0..regions {
                if view.masks[r][pixel] {
                    sums[row * regions + r] += 1.0;
                }
            }
        }
    }
    for (row, s) in seen.iter().enumerate() {
        for r in 0..regions {
            sums[row * regions + r] = if *s > 0 { sums[row * regions + r] / *s as f32 } else { 0.0 };
        }
    }
    Ok(sums)
}

struct Row {
    identity: String,
    expression: String,
    voxels: Vec<u32>,
    features: Vec<f32>,
    seg: Vec<f32>,
}

fn views_of(batches: &[RecordBatch]) -> Result<BTreeMap<(&str, &str), Vec<View>>, table::TableError> {
    // (identity, expression) -> view name -> (camera, region masks in REGIONS order).
    let mut by_item: BTreeMap<(&str, &str), BTreeMap<&str, (Camera, [Option<Vec<bool>>; 2])>> = BTreeMap::new();
    for row in crate::segment::RegionMask::read(batches)? {
        let (w, h) = (row.width, row.height);
        let entry = by_item.entry((row.identity, row.expression)).or_default();
        let (_, slots) =
            entry.entry(row.view).or_insert_with(|| (Camera::protocol(row.yaw_deg, row.pitch_deg, w, h), [None, None]));
        if let Some(slot) = crate::segment::REGIONS.iter().position(|(name, _)| *name == row.region) {
            slots[slot] = Some(unpack_bits(row.mask, (w * h) as usize));
        }
    }
    Ok(by_item
        .into_iter()
        .map(|(key, views)| {
            let views = views
                .into_values()
                .filter_map(|(camera, slots)| {
                    let n = (camera.width * camera.height) as usize;
                    Some(View {
                        camera,
                        masks: slots.into_iter().map(|m| m.unwrap_or_else(|| vec![false; n])).collect(),
                    })
                    .filter(|v| !v.masks.is_empty())
                })
                .collect();
            (key, views)
        })
        .collect())
}

impl Stage for Voxelize {
    type Config = VoxelizeConfig;
    const NAME: &'static str = "voxelize";
    const CODE_VERSION: u32 = 1;
    /// Items and masks from `segment`, meshes from `align`.
    const UPSTREAM: &'static [&'static str] = &[Segment::NAME, Align::NAME];
    /// The meshes are read one at a time, when worked on (`crate::mesh_rows`).
    const UPSTREAM_STREAMED: &'static [(&'static str, &'static str)] = &[(Align::NAME, MESH)];

    fn output_schema(&self) -> SchemaRef {
        VoxelRow::schema()
    }

    fn input_files(
        &self,
        _ctx: &rhpipe_engine::RunContext,
        config: &VoxelizeConfig,
    ) -> Result<Vec<PathBuf>, StageError> {
        Ok(match config.features {
            Features::Latent => walkdir::WalkDir::new(&config.latent_root)
                .sort_by_file_name()
                .into_iter()
                .flatten()
                .filter(|e| e.file_type().is_file())
                .map(|e| e.into_path())
                .collect(),
            Features::Geometry => Vec::new(),
        })
    }

    fn run_shard(
        &self,
        ctx: &ShardContext,
        config: &VoxelizeConfig,
        items: &[Item],
    ) -> Result<ShardOutput, StageError> {
        let device = Device::new("verbose=0").map_err(VoxelizeError::from)?;
        let meshes = crate::mesh_rows::by_item(ctx.upstream(Align::NAME)?, Some(ctx.streamed(Align::NAME, MESH)?))?;
        let views = views_of(ctx.upstream(Segment::NAME)?)?;
        let results: Vec<Vec<Result<Row, Rejection>>> = items
            .par_iter()
            .map(|item| {
                let out = item
                    .expressions
                    .iter()
                    .map(|e| {
                        let key = (item.identity.as_str(), e.as_str());
                        let reject = |code: Code, message: String| {
                            Rejection::expression(
                                &item.identity,
                                e,
                                code,
                                format!("identity {}, expression {e}: {message}", item.identity),
                            )
                            .whole_identity()
                        };
                        let mesh = meshes
                            .get(&key)
                            .ok_or_else(|| reject(Code::MissingMesh, "no aligned mesh".into()))?
                            .decode()
                            .map_err(|err| reject(Code::CorruptMeshRow, err.to_string()))?;
                        let (voxels, geometry) = geometry_features(&mesh);
                        if voxels.is_empty() {
                            return Err(reject(
                                Code::EmptyVoxels,
                                "the mesh occupies no voxel of [-0.5, 0.5]^3".into(),
                            ));
                        }
                        let features = match config.features {
                            Features::Geometry => geometry,
                            Features::Latent => {
                                let stem = config.latent_root.join(&item.identity).join(e);
                                let Some(path) =
                                    ["npz", "npy"].iter().map(|ext| stem.with_extension(ext)).find(|p| p.is_file())
                                else {
                                    return Err(reject(
                                        Code::MissingLatent,
                                        format!(
                                            "no TRELLIS latent at {}.npz or .npy (voxelize.features=latent)",
                                            stem.display()
                                        ),
                                    ));
                                };
                                latent_features(&path, &voxels).map_err(|m| reject(Code::BadLatent, m.to_string()))?
                            }
                        };
                        let item_views = views.get(&key).map(Vec::as_slice).unwrap_or(&[]);
                        let seg = unproject(&device, &mesh, &voxels, item_views, config.unproject_visibility)
                            .map_err(|err| reject(Code::RenderError, err.to_string()))?;
                        Ok(Row { identity: item.identity.clone(), expression: e.clone(), voxels, features, seg })
                    })
                    .collect();
                ctx.tick(1);
                out
            })
            .collect();
        let (rows, rejections) = table::split_outcomes(results.into_iter().flatten().map(|r| r.map(std::iter::once)));
        let (source, channels) = match config.features {
            Features::Geometry => ("geometry", GEOMETRY_CHANNELS.join(",")),
            Features::Latent => ("latent", (0..8).map(|c| format!("latent_{c}")).collect::<Vec<_>>().join(",")),
        };
        let table_rows: Vec<VoxelRow> = rows
            .iter()
            .map(|r| VoxelRow {
                identity: &r.identity,
                expression: &r.expression,
                feature_source: source,
                channels: &channels,
                count: r.voxels.len() as u32,
                voxels: &r.voxels,
                features: &r.features,
                seg: &r.seg,
            })
            .collect();
        Ok(ShardOutput { table: VoxelRow::write(&table_rows)?, rejections })
    }
}
