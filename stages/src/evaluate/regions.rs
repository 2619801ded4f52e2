//! The eye and mouth masks of a view, from voxelize's unprojected segmentation.

use super::*;

/// Per view: the region masks (eye, mouth) where the target's first hits have seg > 0.5.
pub(super) fn region_masks(frame: &Frame, seg: Option<&VoxelField>) -> [Vec<bool>; 2] {
    let n = frame.hit.len();
    let Some(seg) = seg else { return [vec![false; n], vec![false; n]] };
    let regions: Vec<[bool; 2]> = frame
        .hit
        .par_iter()
        .zip(&frame.position)
        .map_init(
            || vec![0.0f32; seg.channels],
            |value, (hit, p)| {
                if !*hit {
                    return [false; 2];
                }
                seg.query_into(*p, value);
                [value[0] > 0.5, value[1] > 0.5]
            },
        )
        .collect();
    [regions.iter().map(|r| r[0]).collect(), regions.iter().map(|r| r[1]).collect()]
}

/// The region masks (eye, mouth) of every view of a target.
pub(super) fn view_regions(frames: &[Frame], seg: Option<&VoxelField>) -> [Vec<Vec<bool>>; 2] {
    let (eye, mouth) = frames.iter().map(|f| region_masks(f, seg)).map(|[a, b]| (a, b)).unzip();
    [eye, mouth]
}

/// Per view, the pixels that can be in a region mask of any of the identity's expressions
/// (a superset, computed from the segmentation fields before anything is rendered). A
/// point's region value is a weighted mean over the voxel centres around it, so it exceeds
/// 0.5 only within one voxel (per axis) of a voxel above 0.5 — 0.45 here, so that float
/// rounding in the mean cannot matter — and a pixel's first hit lies in such a box only if
/// the pixel's ray meets it: its centre inside the box's projection, which its corners'
/// bounding rectangle contains (a pixel of margin).
pub(super) fn region_candidates<'s>(seg: impl Iterator<Item = &'s VoxelField>, cameras: &[Camera]) -> Vec<Vec<bool>> {
    let mut voxels: Vec<u32> = seg
        .flat_map(|field| {
            field.voxels().into_iter().filter(|v| field.at(*v).is_some_and(|values| values.iter().any(|&x| x > 0.45)))
        })
        .collect();
    voxels.sort_unstable();
    voxels.dedup();
    let boxes: Vec<[Vec3; 8]> = voxels
        .iter()
        .map(|&v| {
            let c = rhpipe_geometry::voxel::centre(v).map(f64::from);
            std::array::from_fn(|corner| {
                std::array::from_fn(|k| (c[k] + if corner >> k & 1 == 1 { VOXEL } else { -VOXEL }) as f32)
            })
        })
        .collect();
    cameras
        .iter()
        .map(|camera| {
            let (w, h) = (camera.width as usize, camera.height as usize);
            let mut mask = vec![false; w * h];
            for corners in &boxes {
                let Some(projected) =
                    corners.iter().map(|p| camera.project(*p).map(|(px, _)| px)).collect::<Option<Vec<[f32; 2]>>>()
                else {
                    // A corner behind the camera (not in the protocol's views): every pixel.
                    mask.fill(true);
                    break;
                };
                let span = |axis: usize, size: usize| {
                    let (lo, hi) = projected
                        .iter()
                        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| (lo.min(p[axis]), hi.max(p[axis])));
                    // Pixel x's centre is x + 0.5.
                    let first = ((lo - 0.5).floor() as i64 - 1).clamp(0, size as i64) as usize;
                    let last = ((hi - 0.5).ceil() as i64 + 2).clamp(0, size as i64) as usize;
                    first..last
                };
                let (xs, ys) = (span(0, w), span(1, h));
                for y in ys {
                    mask[y * w + xs.start..y * w + xs.end].fill(true);
                }
            }
            mask
        })
        .collect()
}
