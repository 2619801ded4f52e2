//! PNG headers that declare another size than their data: a decompression bomb's header on
//! a few bytes (shared by the root tests and `geometry/tests/io.rs`, which includes this
//! file by path).
#![allow(dead_code)]

/// Rewrites the IHDR width and height of the PNG starting at `at` (bytes 16..24 after its
/// signature) and the chunk's CRC-32 (over its type and data).
pub fn declare_png_size(bytes: &mut [u8], at: usize, width: u32, height: u32) {
    let png = &mut bytes[at..];
    png[16..20].copy_from_slice(&width.to_be_bytes());
    png[20..24].copy_from_slice(&height.to_be_bytes());
    let mut crc = !0u32;
    for &byte in &png[12..29] {
        crc ^= u32::from(byte);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    png[29..33].copy_from_slice(&(!crc).to_be_bytes());
}

/// A 2 x 2 PNG whose IHDR declares `width` x `height`.
pub fn png_declaring(width: u32, height: u32) -> Vec<u8> {
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &[0u8; 12],
        2,
        2,
        image::ExtendedColorType::Rgb8,
    )
    .unwrap();
    declare_png_size(&mut png, 0, width, height);
    png
}
