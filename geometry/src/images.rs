//! Every image rhpipe decodes from user files — release images, mesh textures (OBJ/MTL and
//! glTF), segmentation masks — goes through [`decode`], which refuses an image whose header
//! declares more pixels than [`MAX_IMAGE_SIDE`] allows before a pixel is decoded.
//!
//! Why: a PNG's pixels are deflated, so a 100 KB file can declare 20000 x 20000 pixels and
//! inflate to 1.6 GB; the `image` crate's default limit (512 MiB per allocation) would still
//! let one such file take a cluster node's memory for every thread decoding one. 4096 per
//! side (64 MiB as RGBA) covers the release's images (512 x 512) and the textures of the
//! reconstruction methods rhpipe imports (1024-4096); a larger texture must be downscaled
//! before import.

use image::{DynamicImage, ImageDecoder, ImageReader, Limits};
use std::io::Cursor;

/// The largest width and height decoded.
pub const MAX_IMAGE_SIDE: u32 = 4096;

/// The most the decoder may allocate: one RGBA image at the largest size, plus a margin for
/// its working rows.
const MAX_DECODE_BYTES: u64 = MAX_IMAGE_SIDE as u64 * MAX_IMAGE_SIDE as u64 * 4 + (16 << 20);

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("the image declares {width} x {height} pixels, more than the {MAX_IMAGE_SIDE} x {MAX_IMAGE_SIDE} rhpipe decodes (not decoded)")]
    TooLarge { width: u32, height: u32 },
    #[error("{0}")]
    Decode(String),
}

/// Decodes a PNG or JPEG (any format the `image` build has) within the limits above; the
/// error says what the file declared.
pub fn decode(bytes: &[u8]) -> Result<DynamicImage, ImageError> {
    let failed = |e: image::ImageError| ImageError::Decode(e.to_string());
    let reader =
        ImageReader::new(Cursor::new(bytes)).with_guessed_format().map_err(|e| ImageError::Decode(e.to_string()))?;
    // The header is read once: its size is checked, then the same decoder decodes.
    let mut decoder = reader.into_decoder().map_err(failed)?;
    let (width, height) = decoder.dimensions();
    if width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(ImageError::TooLarge { width, height });
    }
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_DECODE_BYTES);
    decoder.set_limits(limits).map_err(failed)?;
    DynamicImage::from_decoder(decoder).map_err(failed)
}

/// [`decode`] of a file.
pub fn open(path: &std::path::Path) -> Result<DynamicImage, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    decode(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_image_within_the_limits_decodes() {
        let mut ok = Vec::new();
        image::ImageEncoder::write_image(
            image::codecs::png::PngEncoder::new(&mut ok),
            &[7u8; 3 * 64 * 32],
            64,
            32,
            image::ExtendedColorType::Rgb8,
        )
        .unwrap();
        let img = decode(&ok).unwrap();
        assert_eq!((img.width(), img.height()), (64, 32));
    }
}
