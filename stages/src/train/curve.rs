//! The published curves beside the weights: the training loss, and the learning curve of
//! the held-out identities (`train.validation`), each as a CSV and a plot.

use rhpipe_engine::store::write_atomic;
use rhpipe_engine::EngineError;
use rhpipe_reghead::ValidationScores;
use std::path::Path;

type Rgb = image::Rgb<u8>;
const BLACK: Rgb = image::Rgb([0, 0, 0]);
const LIGHT_BLUE: Rgb = image::Rgb([120, 160, 230]);
const BLUE: Rgb = image::Rgb([30, 80, 200]);

/// The weights, and beside them the loss curve as `<name>.loss.csv` and a plot
/// `<name>.loss.png` (each loss, and its 25-step running mean in black); with learning-curve
/// scores, `<name>.validation.csv` and `<name>.validation.png`.
pub(super) fn publish(
    path: &Path,
    weights: &[u8],
    curve: &[(u32, f64)],
    validation: &[(u32, ValidationScores)],
) -> Result<(), EngineError> {
    write_atomic(path, weights)?;
    let csv: String =
        std::iter::once("step,loss\n".to_string()).chain(curve.iter().map(|(s, l)| format!("{s},{l}\n"))).collect();
    write_atomic(&path.with_extension("loss.csv"), csv.as_bytes())?;
    let last = curve.last().map_or(1, |c| c.0).max(1);
    let mut image = image::RgbImage::from_pixel(640, 360, image::Rgb([255, 255, 255]));
    let panel = Panel { left: 30, top: 30, width: 580, height: 300 };
    panel.axes(&mut image);
    let top = curve.iter().map(|c| c.1).fold(0.0f64, f64::max).max(1e-12);
    let at = |step: u32, loss: f64| panel.at(f64::from(step) / f64::from(last), loss / top);
    for (step, loss) in curve {
        let (x, y) = at(*step, *loss);
        image.put_pixel(x, y, LIGHT_BLUE);
    }
    for i in 0..curve.len() {
        let window = &curve[i.saturating_sub(24)..=i];
        let (x, y) = at(curve[i].0, window.iter().map(|c| c.1).sum::<f64>() / window.len() as f64);
        image.put_pixel(x, y, BLACK);
        image.put_pixel(x, (y + 1).min(panel.top + panel.height), BLACK);
    }
    write_png(&path.with_extension("loss.png"), image)?;
    if !validation.is_empty() {
        publish_validation(path, validation)?;
    }
    Ok(())
}

/// `<name>.validation.csv` (a column per score, empty where missing) and
/// `<name>.validation.png`: one panel per score, from top GT error, PSNR, visible Chamfer,
/// depth error, each from its smallest to its largest value, against log₂ of the step (the
/// curve has converged where a doubling of the steps no longer moves it).
fn publish_validation(path: &Path, validation: &[(u32, ValidationScores)]) -> Result<(), EngineError> {
    let text = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
    let mut csv = String::from("step,gt_error,psnr,chamfer,depth_error\n");
    for (step, s) in validation {
        let row = [s.gt_error, s.psnr, s.chamfer, s.depth_error].map(text).join(",");
        csv.push_str(&format!("{step},{row}\n"));
    }
    write_atomic(&path.with_extension("validation.csv"), csv.as_bytes())?;
    let scores: [fn(&ValidationScores) -> Option<f64>; 4] =
        [|s| s.gt_error, |s| s.psnr, |s| s.chamfer, |s| s.depth_error];
    let (first, last) = (validation[0].0.max(1), validation[validation.len() - 1].0.max(1));
    let span = (f64::from(last) / f64::from(first)).log2().max(1e-9);
    let mut image = image::RgbImage::from_pixel(640, 4 * 150, image::Rgb([255, 255, 255]));
    for (p, score) in scores.iter().enumerate() {
        let panel = Panel { left: 30, top: p as u32 * 150 + 15, width: 580, height: 120 };
        panel.axes(&mut image);
        let points: Vec<(f64, f64)> = validation
            .iter()
            .filter_map(|(step, s)| score(s).map(|v| ((f64::from((*step).max(1)) / f64::from(first)).log2() / span, v)))
            .collect();
        let (low, high) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| (l.min(p.1), h.max(p.1)));
        let range = (high - low).max(1e-12);
        let at = |(x, y): (f64, f64)| (x, (y - low) / range);
        // A line through the scores, and a 5x5 dot on each.
        for pair in points.windows(2) {
            let (a, b) = (at(pair[0]), at(pair[1]));
            for i in 0..=200 {
                let t = f64::from(i) / 200.0;
                let (px, py) = panel.at(a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
                image.put_pixel(px, py, LIGHT_BLUE);
            }
        }
        for point in &points {
            let (px, py) = panel.at(at(*point).0, at(*point).1);
            for dx in 0..5 {
                for dy in 0..5 {
                    let (x, y) = ((px + dx).saturating_sub(2), (py + dy).saturating_sub(2));
                    image.put_pixel(x.min(639), y.min(image.height() - 1), BLUE);
                }
            }
        }
    }
    write_png(&path.with_extension("validation.png"), image)
}

/// A plot's area in an image: x and y in [0, 1] map onto it (y up).
struct Panel {
    left: u32,
    top: u32,
    width: u32,
    height: u32,
}

impl Panel {
    fn at(&self, x: f64, y: f64) -> (u32, u32) {
        let px = self.left + (f64::from(self.width) * x.clamp(0.0, 1.0)) as u32;
        let py = self.top + self.height - (f64::from(self.height) * y.clamp(0.0, 1.0)) as u32;
        (px, py)
    }

    /// The x axis along the bottom, the y axis along the left.
    fn axes(&self, image: &mut image::RgbImage) {
        for x in self.left..self.left + self.width {
            image.put_pixel(x, self.top + self.height, BLACK);
        }
        for y in self.top..self.top + self.height {
            image.put_pixel(self.left, y, BLACK);
        }
    }
}

fn write_png(path: &Path, image: image::RgbImage) -> Result<(), EngineError> {
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(image)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| EngineError::Io { path: path.to_path_buf(), source: std::io::Error::other(e.to_string()) })?;
    write_atomic(path, &png)
}
