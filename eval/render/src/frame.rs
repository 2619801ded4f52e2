//! A rendered view: per-pixel buffers, row-major from the top-left pixel.

use crate::embree::INVALID_ID;
use rhpipe_geometry::Vec3;
use std::path::Path;

/// Which buffers a render fills: a consumer that reads only the surface (the metrics) does
/// not pay for writing the rest, ~25 of the ~70 bytes per pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Buffers {
    /// Every buffer of [`Frame`].
    All,
    /// `hit`, `depth`, `position`, `normal` and `rgb`; `geometric_normal`, `triangle`,
    /// `barycentric` and `label` are left empty.
    Surface,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub hit: Vec<bool>,
    /// z-buffer depth (along the camera's viewing axis, not ray length); `inf` for a miss.
    pub depth: Vec<f32>,
    /// World-space first-hit point (zero for a miss).
    pub position: Vec<Vec3>,
    /// Interpolated shading normal (from the mesh's computed vertex normals), unit length.
    pub normal: Vec<Vec3>,
    /// Unit geometric normal of the hit triangle.
    pub geometric_normal: Vec<Vec3>,
    /// Triangle id; [`INVALID_ID`] for a miss.
    pub triangle: Vec<u32>,
    pub barycentric: Vec<[f32; 2]>,
    /// Unlit albedo composited on white, in [0, 1].
    pub rgb: Vec<Vec3>,
    /// Semantic label of the hit (0 for a miss or unlabelled mesh).
    pub label: Vec<u8>,
}

impl Frame {
    pub fn empty(width: u32, height: u32) -> Frame {
        let n = (width * height) as usize;
        Frame {
            width,
            height,
            hit: vec![false; n],
            depth: vec![f32::INFINITY; n],
            position: vec![[0.0; 3]; n],
            normal: vec![[0.0; 3]; n],
            geometric_normal: vec![[0.0; 3]; n],
            triangle: vec![INVALID_ID; n],
            barycentric: vec![[0.0; 2]; n],
            rgb: vec![[1.0; 3]; n],
            label: vec![0; n],
        }
    }

    /// The `buffers` zeroed (calloc'd lazily by the allocator, so the renderer's parallel
    /// bands do the first touch), the others empty; the renderer then writes every pixel of
    /// each, misses included.
    pub(crate) fn zeroed(width: u32, height: u32, buffers: Buffers) -> Frame {
        let n = (width * height) as usize;
        let all = if buffers == Buffers::All { n } else { 0 };
        Frame {
            width,
            height,
            hit: vec![false; n],
            depth: vec![0.0; n],
            position: vec![[0.0; 3]; n],
            normal: vec![[0.0; 3]; n],
            geometric_normal: vec![[0.0; 3]; all],
            triangle: vec![0; all],
            barycentric: vec![[0.0; 2]; all],
            rgb: vec![[0.0; 3]; n],
            label: vec![0; all],
        }
    }

    /// Whether this frame holds `buffers` at `width x height` (a render into it then
    /// reuses its memory).
    pub(crate) fn holds(&self, width: u32, height: u32, buffers: Buffers) -> bool {
        let n = (width * height) as usize;
        let surface = [self.hit.len(), self.depth.len(), self.position.len(), self.normal.len(), self.rgb.len()]
            .iter()
            .all(|len| *len == n);
        let rest = if buffers == Buffers::All { n } else { 0 };
        let others = [self.geometric_normal.len(), self.triangle.len(), self.barycentric.len(), self.label.len()]
            .iter()
            .all(|len| *len == rest);
        (self.width, self.height) == (width, height) && surface && others
    }

    /// The frame cut into bands of `rows` pixel rows, each with mutable views of every
    /// buffer, so bands can be rendered in parallel straight into the frame.
    pub(crate) fn bands(&mut self, rows: usize) -> Vec<Band<'_>> {
        let n = rows * self.width as usize;
        let hit = self.hit.chunks_mut(n);
        let mut depth = self.depth.chunks_mut(n);
        let mut position = self.position.chunks_mut(n);
        let mut normal = self.normal.chunks_mut(n);
        let mut geometric_normal = self.geometric_normal.chunks_mut(n);
        let mut triangle = self.triangle.chunks_mut(n);
        let mut barycentric = self.barycentric.chunks_mut(n);
        let mut rgb = self.rgb.chunks_mut(n);
        let mut label = self.label.chunks_mut(n);
        let mut bands = Vec::new();
        for h in hit {
            bands.push(Band {
                hit: h,
                depth: depth.next().expect("same length"),
                position: position.next().expect("same length"),
                normal: normal.next().expect("same length"),
                geometric_normal: geometric_normal.next().unwrap_or_default(),
                triangle: triangle.next().unwrap_or_default(),
                barycentric: barycentric.next().unwrap_or_default(),
                rgb: rgb.next().expect("same length"),
                label: label.next().unwrap_or_default(),
            });
        }
        bands
    }

    pub fn index(&self, x: u32, y: u32) -> usize {
        (y * self.width + x) as usize
    }

    /// The colour buffer as 8-bit RGB.
    pub fn rgb8(&self) -> Vec<u8> {
        self.rgb.iter().flat_map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)).collect()
    }

    /// The colour lit for people to look at (the metrics use the unlit `rgb`): Lambert
    /// shading of the albedo by one directional light `towards_light` (unit, world space)
    /// plus a fourth of ambient light; misses stay white.
    pub fn shaded_rgb8(&self, towards_light: Vec3) -> Vec<u8> {
        let to8 = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        (0..self.rgb.len())
            .flat_map(|i| {
                if !self.hit[i] {
                    return [255; 3];
                }
                let n = self.normal[i];
                let lambert = (n[0] * towards_light[0] + n[1] * towards_light[1] + n[2] * towards_light[2]).max(0.0);
                self.rgb[i].map(|c| to8(c * (0.25 + 0.75 * lambert)))
            })
            .collect()
    }

    /// Writes the colour buffer as an 8-bit RGB PNG.
    pub fn save_rgb_png(&self, path: &Path) -> Result<(), image::ImageError> {
        image::save_buffer(path, &self.rgb8(), self.width, self.height, image::ColorType::Rgb8)
    }

    /// Writes `<stem>_rgb.png` (8-bit sRGB-coded as given), `<stem>_depth.png` (16-bit:
    /// depth in units of `depth_scale` metres-per-count, 0 for a miss), `<stem>_normal.png`
    /// ((n + 1) / 2 as 8-bit RGB), `<stem>_mask.png` (8-bit, 255 = hit).
    pub fn save_pngs(&self, dir: &Path, stem: &str, depth_scale: f32) -> Result<(), image::ImageError> {
        std::fs::create_dir_all(dir).map_err(image::ImageError::IoError)?;
        let (w, h) = (self.width, self.height);
        let to8 = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        self.save_rgb_png(&dir.join(format!("{stem}_rgb.png")))?;
        let normal: Vec<u8> = self
            .normal
            .iter()
            .zip(&self.hit)
            .flat_map(|(n, hit)| if *hit { n.map(|c| to8((c + 1.0) / 2.0)) } else { [255; 3] })
            .collect();
        image::save_buffer(dir.join(format!("{stem}_normal.png")), &normal, w, h, image::ColorType::Rgb8)?;
        let mask: Vec<u8> = self.hit.iter().map(|&h| if h { 255 } else { 0 }).collect();
        image::save_buffer(dir.join(format!("{stem}_mask.png")), &mask, w, h, image::ColorType::L8)?;
        let depth: Vec<u16> = self
            .depth
            .iter()
            .map(|&d| if d.is_finite() { (d / depth_scale).round().clamp(0.0, 65535.0) as u16 } else { 0 })
            .collect();
        let depth_image =
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, depth).expect("buffer sized to the frame");
        depth_image.save(dir.join(format!("{stem}_depth.png")))
    }
}

impl Band<'_> {
    /// Writes every buffer of pixel `i` of the band (a hit when `depth` is finite); a band
    /// of a [`Buffers::Surface`] frame has no geometric normal, triangle, barycentrics or label.
    #[allow(clippy::too_many_arguments)]
    pub fn set(
        &mut self,
        i: usize,
        position: Vec3,
        depth: f32,
        normal: Vec3,
        geometric_normal: Vec3,
        triangle: u32,
        barycentric: [f32; 2],
        rgb: Vec3,
        label: u8,
    ) {
        self.hit[i] = depth.is_finite();
        self.depth[i] = depth;
        self.position[i] = position;
        self.normal[i] = normal;
        self.rgb[i] = rgb;
        if !self.triangle.is_empty() {
            self.geometric_normal[i] = geometric_normal;
            self.triangle[i] = triangle;
            self.barycentric[i] = barycentric;
            self.label[i] = label;
        }
    }

    /// Writes pixel `i` as a miss: what [`Frame::empty`] holds there.
    pub fn set_miss(&mut self, i: usize) {
        self.set(i, [0.0; 3], f32::INFINITY, [0.0; 3], [0.0; 3], INVALID_ID, [0.0; 2], [1.0; 3], 0);
    }
}

/// Mutable views of a band of rows of every buffer of a [`Frame`].
pub(crate) struct Band<'a> {
    pub hit: &'a mut [bool],
    pub depth: &'a mut [f32],
    pub position: &'a mut [Vec3],
    pub normal: &'a mut [Vec3],
    pub geometric_normal: &'a mut [Vec3],
    pub triangle: &'a mut [u32],
    pub barycentric: &'a mut [[f32; 2]],
    pub rgb: &'a mut [Vec3],
    pub label: &'a mut [u8],
}
