//! Per-identity contact sheets: target, then per method prediction and error heatmap.

use super::*;

/// A heat colour for an error in [0, 1] (black, red, yellow, white).
pub(super) fn heat(e: f32) -> [u8; 3] {
    let t = (e * 4.0).clamp(0.0, 1.0) * 3.0;
    let c = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(t), c(t - 1.0), c(t - 2.0)]
}

/// Per expression a row: target, then per method prediction and error heatmap.
pub(super) fn contact_sheet(rows: &[&EvalRow], methods: &[String]) -> Result<Vec<u8>, ReportError> {
    let decode =
        |b: &[u8]| image::load_from_memory(b).map(|i| i.to_rgb8()).map_err(|e| ReportError::Image(e.to_string()));
    let expressions: Vec<&str> =
        rows.iter().map(|r| r.expression.as_str()).collect::<BTreeSet<_>>().into_iter().collect();
    let Some(size) =
        rows.iter().find_map(|r| r.thumbnails.as_ref()).map(|t| decode(&t.0)).transpose()?.map(|i| i.width())
    else {
        return Ok(Vec::new());
    };
    let columns = 1 + 2 * methods.len() as u32;
    let mut sheet =
        image::RgbImage::from_pixel(columns * size, expressions.len() as u32 * size, image::Rgb([255, 255, 255]));
    for (y, e) in expressions.iter().enumerate() {
        for (m, method) in methods.iter().enumerate() {
            let Some(row) = rows.iter().find(|r| r.expression == *e && r.method == *method) else { continue };
            let Some((t, p)) = &row.thumbnails else { continue };
            let (t, p) = (decode(t)?, decode(p)?);
            let oy = y as u32 * size;
            if m == 0 {
                image::imageops::replace(&mut sheet, &t, 0, i64::from(oy));
            }
            let ox = (1 + 2 * m as u32) * size;
            image::imageops::replace(&mut sheet, &p, i64::from(ox), i64::from(oy));
            for (x, yy, px) in p.enumerate_pixels() {
                let q = t.get_pixel(x, yy);
                let e = (0..3).map(|c| (f32::from(px[c]) - f32::from(q[c])).abs() / 255.0).sum::<f32>() / 3.0;
                sheet.put_pixel(ox + size + x, oy + yy, image::Rgb(heat(e)));
            }
        }
    }
    let mut bytes = Vec::new();
    image::DynamicImage::ImageRgb8(sheet)
        .write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| ReportError::Image(e.to_string()))?;
    Ok(bytes)
}
