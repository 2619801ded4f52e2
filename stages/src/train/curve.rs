//! The published curves beside the weights: the training loss, and the learning curve of
//! the held-out identities (`train.validation`), each as a CSV and a plot.

use rhpipe_engine::store::write_atomic;
use rhpipe_engine::EngineError;
use rhpipe_reghead::ValidationScores;
use std::path::Path;

use super::glyphs;

type Rgb = image::Rgb<u8>;
/// Side of the plots and the room left of their y axes for the values.
const WIDTH: u32 = 720;
const LEFT: u32 = 80;
const WHITE: Rgb = image::Rgb([255, 255, 255]);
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
    let mut image = image::RgbImage::from_pixel(WIDTH, 400, WHITE);
    glyphs::draw(&mut image, 8, 8, "loss per step (blue) and its 25-step mean (black)", BLACK);
    let panel = Panel::beside_values(34, 320);
    let top = curve.iter().map(|c| c.1).fold(0.0f64, f64::max).max(1e-12);
    panel.axes(&mut image, (top, 0.0));
    for step in [0, last / 2, last] {
        panel.x_tick(&mut image, f64::from(step) / f64::from(last), &step.to_string());
    }
    panel.x_title(&mut image, "step");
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
    let scores: [(&str, fn(&ValidationScores) -> Option<f64>); 4] = [
        ("GT error (lower is better)", |s| s.gt_error),
        ("PSNR, dB (higher is better)", |s| s.psnr),
        ("visible Chamfer (lower is better)", |s| s.chamfer),
        ("depth error (lower is better)", |s| s.depth_error),
    ];
    let (first, last) = (validation[0].0.max(1), validation[validation.len() - 1].0.max(1));
    let span = (f64::from(last) / f64::from(first)).log2().max(1e-9);
    let x_of = |step: u32| (f64::from(step.max(1)) / f64::from(first)).log2() / span;
    const PANEL: u32 = 170;
    let mut image = image::RgbImage::from_pixel(WIDTH, 4 * PANEL, WHITE);
    for (p, (title, score)) in scores.iter().enumerate() {
        let top = p as u32 * PANEL;
        glyphs::draw(&mut image, 8, top + 6, &format!("{title} against the step, log2 axis"), BLACK);
        let panel = Panel::beside_values(top + 26, 110);
        let points: Vec<(f64, f64)> =
            validation.iter().filter_map(|(step, s)| score(s).map(|v| (x_of(*step), v))).collect();
        if points.is_empty() {
            glyphs::draw(&mut image, panel.left + 10, panel.top + 40, "not scored", BLACK);
            continue;
        }
        let (low, high) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| (l.min(p.1), h.max(p.1)));
        panel.axes(&mut image, (high, low));
        // The steps at each doubling from the first scoring, and the last.
        let mut step = first;
        while step < last {
            if f64::from(last) / f64::from(step) > 1.3 {
                panel.x_tick(&mut image, x_of(step), &step.to_string());
            }
            step = step.saturating_mul(2);
        }
        panel.x_tick(&mut image, 1.0, &last.to_string());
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
                    image.put_pixel(x.min(WIDTH - 1), y.min(image.height() - 1), BLUE);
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
    /// The full width of a plot but the room its y axis's values take on the left.
    fn beside_values(top: u32, height: u32) -> Panel {
        Panel { left: LEFT, top, width: WIDTH - LEFT - 20, height }
    }

    fn at(&self, x: f64, y: f64) -> (u32, u32) {
        let px = self.left + (f64::from(self.width) * x.clamp(0.0, 1.0)) as u32;
        let py = self.top + self.height - (f64::from(self.height) * y.clamp(0.0, 1.0)) as u32;
        (px, py)
    }

    /// The x axis along the bottom, the y axis along the left, with the values at its top
    /// and bottom (`range`: top, bottom) written beside it.
    fn axes(&self, image: &mut image::RgbImage, range: (f64, f64)) {
        for x in self.left..self.left + self.width {
            image.put_pixel(x, self.top + self.height, BLACK);
        }
        for y in self.top..self.top + self.height {
            image.put_pixel(self.left, y, BLACK);
        }
        for (value, y) in [(range.0, self.top), (range.1, self.top + self.height)] {
            for x in self.left - 4..self.left {
                image.put_pixel(x, y, BLACK);
            }
            glyphs::draw_right(image, self.left - 7, y.saturating_sub(glyphs::HEIGHT / 2), &tick_value(value), BLACK);
        }
    }

    /// A tick under the x axis at `x` in [0, 1], labelled.
    fn x_tick(&self, image: &mut image::RgbImage, x: f64, label: &str) {
        let (px, bottom) = self.at(x, 0.0);
        for y in bottom..bottom + 4 {
            image.put_pixel(px.min(image.width() - 1), y, BLACK);
        }
        let left = px.saturating_sub(glyphs::width(label) / 2).min(image.width().saturating_sub(glyphs::width(label)));
        glyphs::draw(image, left, bottom + 6, label, BLACK);
    }

    /// The x axis's name at the right end, under the tick labels.
    fn x_title(&self, image: &mut image::RgbImage, title: &str) {
        glyphs::draw_right(
            image,
            self.left + self.width,
            self.top + self.height + 8 + glyphs::HEIGHT + 4,
            title,
            BLACK,
        );
    }
}

/// A value as the axes show it: three significant digits or more.
fn tick_value(value: f64) -> String {
    match value.abs() {
        0.0 => "0".to_string(),
        v if v >= 100.0 => format!("{value:.0}"),
        v if v >= 1.0 => format!("{value:.2}"),
        v => format!("{value:.*}", (2 - v.log10().floor() as i32).max(3) as usize),
    }
}

fn write_png(path: &Path, image: image::RgbImage) -> Result<(), EngineError> {
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(image)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| EngineError::Io { path: path.to_path_buf(), source: std::io::Error::other(e.to_string()) })?;
    write_atomic(path, &png)
}
