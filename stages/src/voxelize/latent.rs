//! The `latent` features' files: numpy `.npy` arrays and TRELLIS's SLAT `.npz`, read with
//! their sizes checked from the header before any data (see the limits below), and sampled
//! at the occupied voxels.

use std::io::Read;
use std::path::Path;

/// The most values a latent array can hold: 8 channels at every voxel of the 64^3 grid (a
/// SLAT's `feats` has at most one row a voxel). A shape declaring more is refused from the
/// header, before any data is read: a deflated `.npz` member inflates a thousandfold (a
/// 1.7 MB file declaring 1.6 GB took voxelize from 398 MB to 2.46 GB before this check).
const MAX_LATENT_VALUES: usize = 8 * 64 * 64 * 64;

/// A `.npy` header longer than this is not numpy's (it pads to 64 bytes).
const MAX_NPY_HEADER: usize = 1 << 16;

/// Why a latent file was refused: the file (and member) it names, and the cause.
#[derive(Debug, thiserror::Error)]
#[error("{name}: {problem}")]
pub struct LatentError {
    pub name: String,
    pub problem: LatentProblem,
}

#[derive(Debug, thiserror::Error)]
pub enum LatentProblem {
    #[error("not a .npy file")]
    NotNpy,
    #[error("truncated header")]
    TruncatedHeader,
    #[error("a {0}-byte header (numpy writes under {MAX_NPY_HEADER})")]
    HugeHeader(usize),
    #[error("{0}")]
    HeaderText(std::str::Utf8Error),
    #[error("Fortran order (expected C order)")]
    FortranOrder,
    #[error("shape {0:?} declares more than the {MAX_LATENT_VALUES} values a latent can hold (8 channels x 64^3 voxels); not read")]
    TooManyValues(Vec<usize>),
    #[error("{found} data bytes for shape {shape:?} of {descr}")]
    DataLength { found: String, shape: Vec<usize>, descr: String },
    #[error("{0}")]
    Io(std::io::Error),
    #[error("dtype '{0}' (expected float32 '<f4')")]
    NotFloat32(String),
    #[error("not an .npz (zip) archive: {0}")]
    NotZip(zip::result::ZipError),
    #[error("no `{0}` array (a TRELLIS SLAT .npz has `feats` and `coords`)")]
    NoMember(String),
    #[error("`feats` dtype '{0}' (expected float32 '<f4')")]
    FeatsDtype(String),
    #[error("`coords` dtype '{0}' (expected uint8 '|u1')")]
    CoordsDtype(String),
    #[error("`feats` shape {0:?} and `coords` shape {1:?} (expected (N, 8) and (N, 3))")]
    MemberShapes(Vec<usize>, Vec<usize>),
    #[error("`coords` row {row} is ({x}, {y}, {z}), outside the 64^3 grid")]
    OutsideGrid { row: usize, x: usize, y: usize, z: usize },
    #[error("shape {0:?} (expected (8, 16, 16, 16) or (8, 64, 64, 64))")]
    Shape(Vec<usize>),
}

/// The error of `problem` in the file (or member) `name`.
fn fail(name: &str) -> impl Fn(LatentProblem) -> LatentError + '_ {
    move |problem| LatentError { name: name.to_string(), problem }
}

/// A `.npy` array's dtype (`descr`) and shape, read from its header.
struct NpyHeader {
    descr: String,
    shape: Vec<usize>,
}

/// Reads a `.npy` header from the start of `reader`; `name` names the array in errors.
fn read_npy_header(reader: &mut impl Read, name: &str) -> Result<NpyHeader, LatentError> {
    let fail = fail(name);
    let mut magic = [0u8; 8];
    reader.read_exact(&mut magic).map_err(|_| fail(LatentProblem::NotNpy))?;
    if &magic[..6] != b"\x93NUMPY" {
        return Err(fail(LatentProblem::NotNpy));
    }
    let header_len = if magic[6] == 1 {
        let mut len = [0u8; 2];
        reader.read_exact(&mut len).map_err(|_| fail(LatentProblem::TruncatedHeader))?;
        usize::from(u16::from_le_bytes(len))
    } else {
        let mut len = [0u8; 4];
        reader.read_exact(&mut len).map_err(|_| fail(LatentProblem::TruncatedHeader))?;
        u32::from_le_bytes(len) as usize
    };
    if header_len > MAX_NPY_HEADER {
        return Err(fail(LatentProblem::HugeHeader(header_len)));
    }
    let mut header = vec![0u8; header_len];
    reader.read_exact(&mut header).map_err(|_| fail(LatentProblem::TruncatedHeader))?;
    let header = std::str::from_utf8(&header).map_err(|e| fail(LatentProblem::HeaderText(e)))?;
    let field = |key: &str| header.split(&format!("'{key}':")).nth(1).map(str::trim).unwrap_or_default().to_string();
    let descr = field("descr").trim_start_matches('\'').split('\'').next().unwrap_or_default().to_string();
    if field("fortran_order").starts_with("True") {
        return Err(fail(LatentProblem::FortranOrder));
    }
    let shape_text = field("shape");
    let inner = shape_text.trim_start_matches('(').split(')').next().unwrap_or_default();
    let shape: Vec<usize> =
        inner.split(',').filter(|s| !s.trim().is_empty()).map(|s| s.trim().parse().unwrap_or(0)).collect();
    Ok(NpyHeader { descr, shape })
}

/// The array's data after its header: exactly the bytes the shape declares, of `size`
/// bytes a value. A shape over [`MAX_LATENT_VALUES`] is refused unread, and at most the
/// declared bytes and one more are read (so a longer file is an error, not an allocation).
fn read_npy_data(reader: &mut impl Read, header: &NpyHeader, size: usize, name: &str) -> Result<Vec<u8>, LatentError> {
    let fail = fail(name);
    let NpyHeader { descr, shape } = header;
    let values = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).filter(|&n| n <= MAX_LATENT_VALUES);
    let Some(values) = values else {
        return Err(fail(LatentProblem::TooManyValues(shape.clone())));
    };
    let expected = values * size;
    let mut data = Vec::with_capacity(expected);
    reader.take(expected as u64 + 1).read_to_end(&mut data).map_err(|e| fail(LatentProblem::Io(e)))?;
    if data.len() != expected {
        let found = if data.len() > expected { "more".to_string() } else { data.len().to_string() };
        return Err(fail(LatentProblem::DataLength { found, shape: shape.clone(), descr: descr.clone() }));
    }
    Ok(data)
}

/// Reads one array: its header, then (for the dtypes latents use) its bounded data.
fn read_npy(reader: &mut impl Read, name: &str) -> Result<(NpyHeader, Vec<u8>), LatentError> {
    let header = read_npy_header(reader, name)?;
    let size = match header.descr.as_str() {
        "<f4" => 4,
        "|u1" | "<u1" => 1,
        // The caller refuses the dtype by name; its data is never needed.
        _ => return Ok((header, Vec::new())),
    };
    let data = read_npy_data(reader, &header, size, name)?;
    Ok((header, data))
}

fn f32_values(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// Reads a float32 C-order `.npy`; returns (shape, values).
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), LatentError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| fail(&name)(LatentProblem::Io(e)))?;
    let (NpyHeader { descr, shape }, data) = read_npy(&mut std::io::BufReader::new(file), &name)?;
    if descr != "<f4" {
        return Err(fail(&name)(LatentProblem::NotFloat32(descr)));
    }
    Ok((shape, f32_values(&data)))
}

/// Reads a TRELLIS structured latent (`dataset_toolkits/encode_latent.py`: `np.savez_compressed`
/// of `feats`, float32 N x 8, and `coords`, uint8 N x 3, indices in the 64^3 grid; stored or
/// deflated members) as a dense (8, 64, 64, 64) grid, zero where no coordinate is given.
/// Each member is inflated only as far as its header declares, within the latent's bound.
pub fn read_slat_npz(path: &Path) -> Result<Vec<f32>, LatentError> {
    let name = path.display().to_string();
    let fail = fail(&name);
    let file = std::fs::File::open(path).map_err(|e| fail(LatentProblem::Io(e)))?;
    let mut archive = zip::ZipArchive::new(file).map_err(|e| fail(LatentProblem::NotZip(e)))?;
    let mut member = |member: &str| -> Result<(NpyHeader, Vec<u8>), LatentError> {
        let mut entry =
            archive.by_name(&format!("{member}.npy")).map_err(|_| fail(LatentProblem::NoMember(member.to_string())))?;
        read_npy(&mut entry, &format!("{name} `{member}`"))
    };
    let (NpyHeader { descr: feats_descr, shape: feats_shape }, feats_data) = member("feats")?;
    let (NpyHeader { descr: coords_descr, shape: coords_shape }, coords_data) = member("coords")?;
    if feats_descr != "<f4" {
        return Err(fail(LatentProblem::FeatsDtype(feats_descr)));
    }
    if !matches!(coords_descr.as_str(), "|u1" | "<u1") {
        return Err(fail(LatentProblem::CoordsDtype(coords_descr)));
    }
    let n = match (feats_shape.as_slice(), coords_shape.as_slice()) {
        ([n, 8], [m, 3]) if n == m => *n,
        (f, c) => return Err(fail(LatentProblem::MemberShapes(f.to_vec(), c.to_vec()))),
    };
    let values = f32_values(&feats_data);
    let mut dense = vec![0.0f32; 8 * 64 * 64 * 64];
    for row in 0..n {
        let [x, y, z] = [coords_data[row * 3], coords_data[row * 3 + 1], coords_data[row * 3 + 2]].map(usize::from);
        if x >= 64 || y >= 64 || z >= 64 {
            return Err(fail(LatentProblem::OutsideGrid { row, x, y, z }));
        }
        for c in 0..8 {
            dense[((c * 64 + x) * 64 + y) * 64 + z] = values[row * 8 + c];
        }
    }
    Ok(dense)
}

/// Samples an (8, R, R, R) latent at the voxel centres (trilinear for R = 16).
pub(super) fn latent_features(path: &Path, voxels: &[u32]) -> Result<Vec<f32>, LatentError> {
    let (shape, values) = if path.extension().is_some_and(|e| e == "npz") {
        (vec![8, 64, 64, 64], read_slat_npz(path)?)
    } else {
        read_npy_f32(path)?
    };
    let r = match shape.as_slice() {
        [8, 16, 16, 16] => 16usize,
        [8, 64, 64, 64] => 64,
        other => return Err(fail(&path.display().to_string())(LatentProblem::Shape(other.to_vec()))),
    };
    let at = |c: usize, x: usize, y: usize, z: usize| values[((c * r + x) * r + y) * r + z];
    let mut out = Vec::with_capacity(voxels.len() * 8);
    for &v in voxels {
        let idx = rhpipe_geometry::voxel::unlinear(v);
        // TRELLIS indexes its grids [c, x, y, z]; a latent cell spans 64/r voxels.
        let g = idx.map(|i| ((i as f64 + 0.5) * r as f64 / 64.0 - 0.5).clamp(0.0, (r - 1) as f64));
        let b = g.map(|x| x.floor() as usize);
        let f = [g[0] - b[0] as f64, g[1] - b[1] as f64, g[2] - b[2] as f64];
        for c in 0..8 {
            let mut s = 0.0f64;
            for corner in 0..8usize {
                let o = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
                let p = [(b[0] + o[0]).min(r - 1), (b[1] + o[1]).min(r - 1), (b[2] + o[2]).min(r - 1)];
                let w: f64 = (0..3).map(|k| if o[k] == 1 { f[k] } else { 1.0 - f[k] }).product();
                s += w * f64::from(at(c, p[0], p[1], p[2]));
            }
            out.push(s as f32);
        }
    }
    Ok(out)
}
