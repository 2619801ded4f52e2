//! Where each anchor looks: the target's voxel tokens as a field, the global tokens drawn
//! from its valid voxels, and the local neighbourhood of a coarsely warped anchor — the
//! paper's structured multi-radius stencil or, for the ablation, the nearest valid voxels.
//! Pure Rust (no libtorch): the network calls it between its global and local stages.

use crate::config::{Neighbourhood, TOKEN_CHANNELS};
use rayon::prelude::*;
use rhpipe_geometry::rng::Rng;
use rhpipe_geometry::voxel::{self, VoxelField, GRID, VOXEL};
use rhpipe_geometry::Vec3;

/// Slots per anchor: 8 + 26 + 26.
pub const SLOTS: usize = 60;

/// The stencil's integer offsets (appendix: "8 offsets at r = 1 and 26 offsets at r = 2
/// and r = 3"): the unit cube's 8 corners, then the 26 directions of the 3x3x3 shell
/// scaled by 2 and by 3 — thin shells, evenly spread, a fixed token budget.
pub fn stencil_offsets() -> Vec<[i32; 3]> {
    let mut offsets = Vec::with_capacity(SLOTS);
    for corner in 0..8 {
        offsets.push([
            if corner & 1 == 0 { -1 } else { 1 },
            if corner & 2 == 0 { -1 } else { 1 },
            if corner & 4 == 0 { -1 } else { 1 },
        ]);
    }
    for radius in [2, 3] {
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    if (dx, dy, dz) != (0, 0, 0) {
                        offsets.push([dx * radius, dy * radius, dz * radius]);
                    }
                }
            }
        }
    }
    offsets
}

/// One expression's voxel tokens: 8 feature channels then the 2 segmentation channels,
/// per occupied voxel of the 64^3 grid.
#[derive(Clone)]
pub struct TokenField {
    pub field: VoxelField,
}

impl TokenField {
    /// From `voxelize`'s columns: `features` 8 per voxel, `seg` 2 per voxel. Without
    /// `segmentation` (the ablation) the segmentation channels are zero.
    pub fn new(voxels: &[u32], features: &[f32], seg: &[f32], segmentation: bool) -> TokenField {
        let mut rows = Vec::with_capacity(voxels.len() * TOKEN_CHANNELS);
        for v in 0..voxels.len() {
            rows.extend_from_slice(&features[v * 8..v * 8 + 8]);
            rows.extend(if segmentation { [seg[v * 2], seg[v * 2 + 1]] } else { [0.0, 0.0] });
        }
        TokenField { field: VoxelField::new(voxels, rows, TOKEN_CHANNELS) }
    }

    /// From the two fields `voxelize` gives (8 features, 2 segmentation channels).
    pub fn from_fields(features: &VoxelField, seg: &VoxelField, segmentation: bool) -> TokenField {
        let voxels = features.voxels();
        let mut f = Vec::with_capacity(voxels.len() * 8);
        let mut s = Vec::with_capacity(voxels.len() * 2);
        for v in &voxels {
            f.extend_from_slice(features.at(*v).unwrap_or(&[0.0; 8]));
            s.extend_from_slice(seg.at(*v).unwrap_or(&[0.0; 2]));
        }
        TokenField::new(&voxels, &f, &s, segmentation)
    }

    /// Trilinear, validity-aware tokens at any point.
    pub fn query(&self, p: Vec3) -> Vec<f32> {
        self.field.query(p)
    }

    pub fn at(&self, voxel: u32) -> Option<&[f32]> {
        self.field.at(voxel)
    }

    /// Per valid voxel, what a local slot on it carries: its tokens, then their difference to
    /// the `neutral` field at the voxel's centre. Once per target voxel (~15k), not per slot
    /// (180,000 per target at K = 3000, many on the same voxels).
    pub fn slot_features(&self, neutral: &TokenField) -> VoxelField {
        let voxels = self.field.voxels();
        let rows: Vec<f32> = voxels
            .par_iter()
            .flat_map_iter(|v| {
                let own = self.field.at(*v).unwrap_or(&[0.0; TOKEN_CHANNELS]);
                let difference: Vec<f32> =
                    own.iter().zip(neutral.query(voxel::centre(*v))).map(|(t, n)| t - n).collect();
                own.iter().copied().chain(difference)
            })
            .collect();
        VoxelField::new(&voxels, rows, 2 * TOKEN_CHANNELS)
    }

    /// `count` distinct valid voxels drawn from `rng` (all of them when there are fewer),
    /// in draw order: the global tokens.
    pub fn draw_global(&self, count: usize, rng: &mut Rng) -> Vec<u32> {
        let mut voxels = self.field.voxels();
        let take = count.min(voxels.len());
        for i in 0..take {
            let j = i + rng.below(voxels.len() - i);
            voxels.swap(i, j);
        }
        voxels.truncate(take);
        voxels
    }

    /// What a target offers each slot, built once per target (see `Slots`).
    pub fn slots(&self, kind: Neighbourhood, snap_radius: usize) -> Slots<'_> {
        let snapped = (kind == Neighbourhood::Stencil).then(|| self.snap_table(snap_radius as i32));
        Slots { field: self, kind, snap_radius: snap_radius as i32, snapped }
    }

    /// Per in-grid cell, the (squared distance, index) of its nearest valid voxel within
    /// `radius` (Chebyshev), packed so that the smaller key is the nearer voxel and, at equal
    /// distance, the lower index — `snap`'s order. Spread from each valid voxel over its
    /// cube: ~15k voxels x 27 cells, where searching a cube per slot costs 180,000 x 27
    /// lookups per target at K = 3000. A valid cell is its own nearest (distance 0).
    fn snap_table(&self, radius: i32) -> Vec<u64> {
        let mut table = vec![u64::MAX; GRID * GRID * GRID];
        for v in self.field.voxels() {
            let centre = voxel::unlinear(v).map(|c| c as i32);
            for cell in cube(centre, radius).filter(|c| c.iter().all(|x| (0..GRID as i32).contains(x))) {
                let d2: i32 = (0..3).map(|k| (cell[k] - centre[k]).pow(2)).sum();
                let slot = &mut table[voxel::linear(cell[0] as usize, cell[1] as usize, cell[2] as usize) as usize];
                *slot = (*slot).min((d2 as u64) << 32 | u64::from(v));
            }
        }
        table
    }

    fn valid(&self, cell: [i32; 3]) -> Option<u32> {
        if cell.iter().any(|c| *c < 0 || *c >= GRID as i32) {
            return None;
        }
        let v = voxel::linear(cell[0] as usize, cell[1] as usize, cell[2] as usize);
        self.field.at(v).map(|_| v)
    }

    /// The nearest valid voxel to `cell` within `radius` (Chebyshev), ties by index.
    fn snap(&self, cell: [i32; 3], radius: i32) -> Option<u32> {
        if radius == 0 {
            return None;
        }
        let centre = cell.map(|c| f64::from(c) + 0.5);
        cube(cell, radius)
            .filter_map(|c| self.valid(c).map(|v| (distance2(centre, c), v)))
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
            .map(|(_, v)| v)
    }
}

/// One target's slot lookup for the local matcher: the stencil's cells resolved through
/// the target's snap table (cells outside the grid, which the table does not cover, are
/// resolved as `snap` does), or the k-NN ablation's search.
pub struct Slots<'a> {
    field: &'a TokenField,
    kind: Neighbourhood,
    snap_radius: i32,
    snapped: Option<Vec<u64>>,
}

impl Slots<'_> {
    /// The `SLOTS` voxels anchor position `p` (canonical frame) gathers; `None` = a masked
    /// slot (no valid voxel there, even after snapping).
    pub fn of(&self, p: Vec3, offsets: &[[i32; 3]]) -> Vec<Option<u32>> {
        let g = p.map(|x| (f64::from(x) + 0.5) / VOXEL);
        let base = g.map(|c| c.floor() as i32);
        match (&self.snapped, self.kind) {
            (Some(table), Neighbourhood::Stencil) => offsets
                .iter()
                .map(|o| {
                    let cell = [base[0] + o[0], base[1] + o[1], base[2] + o[2]];
                    if cell.iter().all(|c| (0..GRID as i32).contains(c)) {
                        let key = table[voxel::linear(cell[0] as usize, cell[1] as usize, cell[2] as usize) as usize];
                        (key != u64::MAX).then_some(key as u32)
                    } else {
                        self.field.snap(cell, self.snap_radius)
                    }
                })
                .collect(),
            _ => {
                // Every valid voxel of the cube that holds the stencil (radius 3 + 1), by
                // distance from the anchor; ties by index.
                let mut found: Vec<(f64, u32)> =
                    cube(base, 4).filter_map(|c| self.field.valid(c).map(|v| (distance2(g, c), v))).collect();
                found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                (0..SLOTS).map(|m| found.get(m).map(|(_, v)| *v)).collect()
            }
        }
    }
}

/// The cells of the cube `centre ± radius`.
fn cube(centre: [i32; 3], radius: i32) -> impl Iterator<Item = [i32; 3]> {
    (-radius..=radius).flat_map(move |dz| {
        (-radius..=radius)
            .flat_map(move |dy| (-radius..=radius).map(move |dx| [centre[0] + dx, centre[1] + dy, centre[2] + dz]))
    })
}

/// Squared distance from a point in voxel coordinates to a cell's centre.
fn distance2(g: [f64; 3], cell: [i32; 3]) -> f64 {
    (0..3).map(|k| (f64::from(cell[k]) + 0.5 - g[k]).powi(2)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slab() -> TokenField {
        // A plane of voxels at k = 32, i, j in 20..44.
        let voxels: Vec<u32> = (20..44).flat_map(|j| (20..44).map(move |i| voxel::linear(i, j, 32))).collect();
        let features: Vec<f32> = voxels.iter().flat_map(|v| [*v as f32; 8]).collect();
        let seg = vec![0.5; voxels.len() * 2];
        TokenField::new(&voxels, &features, &seg, true)
    }

    #[test]
    fn the_stencil_has_the_papers_shells() {
        let offsets = stencil_offsets();
        assert_eq!(offsets.len(), SLOTS);
        let chebyshev = |o: &[i32; 3]| o.iter().map(|c| c.abs()).max().unwrap_or(0);
        assert_eq!(offsets.iter().filter(|o| chebyshev(o) == 1).count(), 8);
        assert_eq!(offsets.iter().filter(|o| chebyshev(o) == 2).count(), 26);
        assert_eq!(offsets.iter().filter(|o| chebyshev(o) == 3).count(), 26);
        let unique: std::collections::BTreeSet<_> = offsets.iter().collect();
        assert_eq!(unique.len(), SLOTS);
    }

    #[test]
    fn slots_off_the_surface_snap_or_stay_masked() {
        let field = slab();
        let on = voxel::centre(voxel::linear(30, 30, 32));
        let offsets = stencil_offsets();
        let masked = field.slots(Neighbourhood::Stencil, 0).of(on, &offsets);
        let snapped = field.slots(Neighbourhood::Stencil, 1).of(on, &offsets);
        // Without snapping only the in-plane offsets (dz = 0) are valid: 8 + 8 at r = 2, 3.
        assert_eq!(masked.iter().filter(|s| s.is_some()).count(), 16);
        // Offsets one voxel off the plane (the corners) snap onto it; r = 2, 3 off-plane
        // slots are 2-3 voxels away and stay masked.
        assert_eq!(snapped.iter().filter(|s| s.is_some()).count(), 24);
        for (m, s) in masked.iter().zip(&snapped) {
            if m.is_some() {
                assert_eq!(m, s);
            }
        }
        let knn = field.slots(Neighbourhood::Knn, 0).of(on, &offsets);
        assert!(knn.iter().all(|s| s.is_some()));
        assert_eq!(knn[0], Some(voxel::linear(30, 30, 32)));
    }

    #[test]
    fn the_snap_table_resolves_slots_as_the_search_does() {
        // A bumpy surface (two slabs and scattered voxels near the grid's faces, so that some
        // stencil cells fall outside the grid) against the cube search, every radius.
        let mut rng = Rng::new(5, 1);
        let mut voxels: Vec<u32> =
            (20..44).flat_map(|j| (20..44).map(move |i| voxel::linear(i, j, 32 + (i + j) % 3))).collect();
        voxels.extend((0..400).map(|_| voxel::linear(rng.below(GRID), rng.below(GRID), [0, 1, 62, 63][rng.below(4)])));
        let features: Vec<f32> = voxels.iter().flat_map(|v| [*v as f32; 8]).collect();
        let field = TokenField::new(&voxels, &features, &vec![0.0; voxels.len() * 2], true);
        let offsets = stencil_offsets();
        for radius in 0..3 {
            let slots = field.slots(Neighbourhood::Stencil, radius);
            for _ in 0..500 {
                let p: Vec3 = [0, 1, 2].map(|_| (rng.below(1000) as f32 / 1000.0 - 0.5) * 1.02);
                let g = p.map(|x| (f64::from(x) + 0.5) / VOXEL);
                let base = g.map(|c| c.floor() as i32);
                let searched: Vec<Option<u32>> = offsets
                    .iter()
                    .map(|o| {
                        let cell = [base[0] + o[0], base[1] + o[1], base[2] + o[2]];
                        field.valid(cell).or_else(|| field.snap(cell, radius as i32))
                    })
                    .collect();
                assert_eq!(slots.of(p, &offsets), searched, "radius {radius} at {p:?}");
            }
        }
    }

    #[test]
    fn slot_features_are_the_tokens_and_their_difference_to_the_neutral() {
        let target = slab();
        let neutral = TokenField::new(&[voxel::linear(30, 30, 32)], &[1.0; 8], &[0.25, 0.5], true);
        let features = target.slot_features(&neutral);
        let v = voxel::linear(30, 30, 32);
        let row = features.at(v).unwrap();
        assert_eq!(&row[..TOKEN_CHANNELS], target.at(v).unwrap());
        for c in 0..TOKEN_CHANNELS {
            assert_eq!(row[TOKEN_CHANNELS + c], target.at(v).unwrap()[c] - neutral.query(voxel::centre(v))[c]);
        }
    }

    #[test]
    fn global_tokens_are_distinct_and_seeded() {
        let field = slab();
        let a = field.draw_global(100, &mut Rng::new(1, 2));
        assert_eq!(a, field.draw_global(100, &mut Rng::new(1, 2)));
        assert_ne!(a, field.draw_global(100, &mut Rng::new(2, 2)));
        let unique: std::collections::BTreeSet<_> = a.iter().collect();
        assert_eq!(unique.len(), 100);
        assert_eq!(field.draw_global(10_000, &mut Rng::new(1, 2)).len(), 24 * 24);
    }

    #[test]
    fn segmentation_is_zeroed_by_the_ablation() {
        let v = [voxel::linear(1, 2, 3)];
        let on = TokenField::new(&v, &[1.0; 8], &[0.7, 0.2], true);
        let off = TokenField::new(&v, &[1.0; 8], &[0.7, 0.2], false);
        assert_eq!(&on.at(v[0]).unwrap()[8..], &[0.7, 0.2]);
        assert_eq!(&off.at(v[0]).unwrap()[8..], &[0.0, 0.0]);
    }
}
