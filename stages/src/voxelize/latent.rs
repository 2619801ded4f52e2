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

/// A `.npy` array's dtype (`descr`) and shape, read from its header.
struct NpyHeader {
    descr: String,
    shape: Vec<usize>,
}

/// Reads a `.npy` header from the start of `reader`; `name` names the array in errors.
fn read_npy_header(reader: &mut impl Read, name: &str) -> Result<NpyHeader, String> {
    let mut magic = [0u8; 8];
    reader.read_exact(&mut magic).map_err(|_| format!("{name}: not a .npy file"))?;
    if &magic[..6] != b"\x93NUMPY" {
        return Err(format!("{name}: not a .npy file"));
    }
    let header_len = if magic[6] == 1 {
        let mut len = [0u8; 2];
        reader.read_exact(&mut len).map_err(|_| format!("{name}: truncated header"))?;
        usize::from(u16::from_le_bytes(len))
    } else {
        let mut len = [0u8; 4];
        reader.read_exact(&mut len).map_err(|_| format!("{name}: truncated header"))?;
        u32::from_le_bytes(len) as usize
    };
    if header_len > MAX_NPY_HEADER {
        return Err(format!("{name}: a {header_len}-byte header (numpy writes under {MAX_NPY_HEADER})"));
    }
    let mut header = vec![0u8; header_len];
    reader.read_exact(&mut header).map_err(|_| format!("{name}: truncated header"))?;
    let header = std::str::from_utf8(&header).map_err(|e| format!("{name}: {e}"))?;
    let field = |key: &str| header.split(&format!("'{key}':")).nth(1).map(str::trim).unwrap_or_default().to_string();
    let descr = field("descr").trim_start_matches('\'').split('\'').next().unwrap_or_default().to_string();
    if field("fortran_order").starts_with("True") {
        return Err(format!("{name}: Fortran order (expected C order)"));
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
fn read_npy_data(reader: &mut impl Read, header: &NpyHeader, size: usize, name: &str) -> Result<Vec<u8>, String> {
    let NpyHeader { descr, shape } = header;
    let values = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).filter(|&n| n <= MAX_LATENT_VALUES);
    let Some(values) = values else {
        return Err(format!("{name}: shape {shape:?} declares more than the {MAX_LATENT_VALUES} values a latent can hold (8 channels x 64^3 voxels); not read"));
    };
    let expected = values * size;
    let mut data = Vec::with_capacity(expected);
    reader.take(expected as u64 + 1).read_to_end(&mut data).map_err(|e| format!("{name}: {e}"))?;
    if data.len() != expected {
        let found = if data.len() > expected { "more".to_string() } else { data.len().to_string() };
        return Err(format!("{name}: {found} data bytes for shape {shape:?} of {descr}"));
    }
    Ok(data)
}

/// Reads one array: its header, then (for the dtypes latents use) its bounded data.
fn read_npy(reader: &mut impl Read, name: &str) -> Result<(NpyHeader, Vec<u8>), String> {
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
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), String> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| format!("{name}: {e}"))?;
    let (NpyHeader { descr, shape }, data) = read_npy(&mut std::io::BufReader::new(file), &name)?;
    if descr != "<f4" {
        return Err(format!("{name}: dtype '{descr}' (expected float32 '<f4')"));
    }
    Ok((shape, f32_values(&data)))
}

/// Reads a TRELLIS structured latent (`dataset_toolkits/encode_latent.py`: `np.savez_compressed`
/// of `feats`, float32 N x 8, and `coords`, uint8 N x 3, indices in the 64^3 grid; stored or
/// deflated members) as a dense (8, 64, 64, 64) grid, zero where no coordinate is given.
/// Each member is inflated only as far as its header declares, within the latent's bound.
pub fn read_slat_npz(path: &Path) -> Result<Vec<f32>, String> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| format!("{name}: {e}"))?;
    let mut archive = zip::ZipArchive::new(file).map_err(|e| format!("{name}: not an .npz (zip) archive: {e}"))?;
    let mut member = |member: &str| -> Result<(NpyHeader, Vec<u8>), String> {
        let mut entry = archive
            .by_name(&format!("{member}.npy"))
            .map_err(|_| format!("{name}: no `{member}` array (a TRELLIS SLAT .npz has `feats` and `coords`)"))?;
        read_npy(&mut entry, &format!("{name} `{member}`"))
    };
    let (NpyHeader { descr: feats_descr, shape: feats_shape }, feats_data) = member("feats")?;
    let (NpyHeader { descr: coords_descr, shape: coords_shape }, coords_data) = member("coords")?;
    if feats_descr != "<f4" {
        return Err(format!("{name}: `feats` dtype '{feats_descr}' (expected float32 '<f4')"));
    }
    if !matches!(coords_descr.as_str(), "|u1" | "<u1") {
        return Err(format!("{name}: `coords` dtype '{coords_descr}' (expected uint8 '|u1')"));
    }
    let n = match (feats_shape.as_slice(), coords_shape.as_slice()) {
        ([n, 8], [m, 3]) if n == m => *n,
        (f, c) => {
            return Err(format!("{name}: `feats` shape {f:?} and `coords` shape {c:?} (expected (N, 8) and (N, 3))"))
        }
    };
    let values = f32_values(&feats_data);
    let mut dense = vec![0.0f32; 8 * 64 * 64 * 64];
    for row in 0..n {
        let [x, y, z] = [coords_data[row * 3], coords_data[row * 3 + 1], coords_data[row * 3 + 2]].map(usize::from);
        if x >= 64 || y >= 64 || z >= 64 {
            return Err(format!("{name}: `coords` row {row} is ({x}, {y}, {z}), outside the 64^3 grid"));
        }
        for c in 0..8 {
            dense[((c * 64 + x) * 64 + y) * 64 + z] = values[row * 8 + c];
        }
    }
    Ok(dense)
}

/// Samples an (8, R, R, R) latent at the voxel centres (trilinear for R = 16).
pub(super) fn latent_features(path: &Path, voxels: &[u32]) -> Result<Vec<f32>, String> {
    let (shape, values) = if path.extension().is_some_and(|e| e == "npz") {
        (vec![8, 64, 64, 64], read_slat_npz(path)?)
    } else {
        read_npy_f32(path)?
    };
    let r = match shape.as_slice() {
        [8, 16, 16, 16] => 16usize,
        [8, 64, 64, 64] => 64,
        other => {
            return Err(format!("{}: shape {other:?} (expected (8, 16, 16, 16) or (8, 64, 64, 64))", path.display()))
        }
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
