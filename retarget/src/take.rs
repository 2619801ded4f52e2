//! Tracker takes: what face-tracking tools write, read by header name (never by position)
//! into frames of ARKit coefficients and head rotations.
//!
//! - **Live Link Face CSV** (the iPhone app's export): `Timecode,BlendShapeCount,` (or
//!   `BlendshapeCount`), ARKit's 52 names in PascalCase in any order, then the head's and the
//!   eyes' yaw/pitch/roll. The timecode is `HH:MM:SS:FF.fff` (`FF` the frame within the
//!   second); the file states no frame rate: `fps` when given, else the rate the timecodes
//!   show (the frame field wraps once a take spans a second boundary), else 60. Head angles in
//!   radians; a take whose head angles are all zero has no pose (tracking was off).
//! - **MediaPipe FaceLandmarker JSON lines** (rhpipe's format for its results, one object per
//!   frame): `{"t": seconds, "blendshapes": {categoryName: score, ...},
//!   "facialTransformationMatrix": [[4 numbers] x 4 rows]}`; `blendshapes` has `_neutral`
//!   (ignored) and ARKit's names but `tongueOut` (optional); the matrix is optional and
//!   row-major, as the Python API's `facial_transformation_matrixes[0]`.
//!
//! Every coefficient must be a finite number in [0, 1] (within [`COEFFICIENT_TOLERANCE`],
//! clamped); times must increase. A frame that cannot be read is an error naming the file,
//! line and column, never a frame of zeros.

use crate::arkit::{self, Coefficients};
use crate::pose::{self, Quat};
use std::path::{Path, PathBuf};

/// Trackers overshoot [0, 1] by float noise; beyond this a value is an error.
pub const COEFFICIENT_TOLERANCE: f32 = 1e-3;

/// The frame rate of a Live Link take when neither `fps` nor its timecodes give one.
pub const DEFAULT_FPS: f32 = 60.0;

#[derive(Debug, thiserror::Error)]
pub enum TakeError {
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error("{}, line {line}: {message}", path.display())]
    Line { path: PathBuf, line: usize, message: String },
    #[error("{}, line {line}, column `{column}`: {message}", path.display())]
    Cell { path: PathBuf, line: usize, column: String, message: String },
}

#[derive(Debug, Clone, PartialEq)]
pub struct TrackedFrame {
    /// Seconds from the take's first frame.
    pub time: f32,
    pub coefficients: Coefficients,
    /// The head's rotation in the tracker's frame, when the take has a pose.
    pub head: Option<Quat>,
    /// The 1-based line of the file this frame came from.
    pub line: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Take {
    pub path: PathBuf,
    /// Frames per second: given, derived from the timecodes, or 1 / the median step.
    pub fps: f32,
    pub frames: Vec<TrackedFrame>,
}

/// Reads a take by extension: `.csv` (Live Link Face) or `.jsonl` / `.ndjson` (MediaPipe).
pub fn read_take(path: &Path, fps: Option<f32>) -> Result<Take, TakeError> {
    let file_error = |message: String| TakeError::File { path: path.to_path_buf(), message };
    if let Some(fps) = fps.filter(|f| !(f.is_finite() && *f > 0.0)) {
        return Err(file_error(format!("fps={fps}: expected a positive number of frames per second")));
    }
    let text = std::fs::read_to_string(path).map_err(|e| file_error(e.to_string()))?;
    match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("csv") => live_link_csv(path, &text, fps),
        Some("jsonl" | "ndjson") => mediapipe_jsonl(path, &text),
        _ => Err(file_error("unknown take format: expected a Live Link Face .csv or MediaPipe .jsonl".to_string())),
    }
}

/// A coefficient read from a file: finite, in [0, 1] within the tolerance, clamped.
fn coefficient(value: f32) -> Result<f32, String> {
    if !value.is_finite() {
        return Err(format!("{value} is not a finite number"));
    }
    if !(-COEFFICIENT_TOLERANCE..=1.0 + COEFFICIENT_TOLERANCE).contains(&value) {
        return Err(format!("{value} is outside ARKit's coefficient range [0, 1]"));
    }
    Ok(value.clamp(0.0, 1.0))
}

enum Column {
    Coefficient(usize),
    /// HeadYaw, HeadPitch, HeadRoll.
    Head(usize),
    /// The eyes' angles: read and checked, not used (the character's eyes are blendshapes).
    EyeAngle,
}

const HEAD: [&str; 3] = ["HeadYaw", "HeadPitch", "HeadRoll"];
const EYE_ANGLES: [&str; 6] =
    ["LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll"];

/// `HH:MM:SS:FF.fff` → (seconds, frame within the second with its fraction).
fn timecode(text: &str) -> Result<(u32, f64), String> {
    let parts: Vec<&str> = text.trim().split(':').collect();
    let bad = || format!("`{text}` is not a timecode HH:MM:SS:FF.fff");
    let [h, m, s, f] = parts[..] else { return Err(bad()) };
    let int = |p: &str, max: u32| p.parse::<u32>().ok().filter(|v| *v < max).ok_or_else(bad);
    let frame: f64 = f.parse().ok().filter(|v: &f64| v.is_finite() && *v >= 0.0).ok_or_else(bad)?;
    Ok((int(h, 100)? * 3600 + int(m, 60)? * 60 + int(s, 60)?, frame))
}

fn live_link_csv(path: &Path, text: &str, fps: Option<f32>) -> Result<Take, TakeError> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r')));
    let cell = |line: usize, column: &str, message: String| TakeError::Cell {
        path: path.to_path_buf(),
        line,
        column: column.to_string(),
        message,
    };
    let (_, header) = lines
        .by_ref()
        .find(|(_, l)| !l.trim().is_empty())
        .ok_or_else(|| TakeError::File { path: path.to_path_buf(), message: "empty file".to_string() })?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let header_error = |message: String| TakeError::Line { path: path.to_path_buf(), line: 1, message };
    if names.len() < 2 || names[0] != "Timecode" || !names[1].eq_ignore_ascii_case("BlendShapeCount") {
        return Err(header_error(format!(
            "a Live Link Face header starts `Timecode,BlendShapeCount,` (got `{}`)",
            names.iter().take(2).copied().collect::<Vec<_>>().join(",")
        )));
    }
    let mut columns = Vec::new();
    let mut seen = std::collections::BTreeMap::new();
    for name in &names[2..] {
        let column = if let Some(i) = arkit::index(name) {
            Column::Coefficient(i)
        } else if let Some(i) = HEAD.iter().position(|h| h == name) {
            Column::Head(i)
        } else if EYE_ANGLES.contains(name) {
            Column::EyeAngle
        } else {
            return Err(header_error(format!("unknown column `{name}` (not an ARKit blendshape or a head/eye angle)")));
        };
        if seen.insert(name.to_ascii_lowercase(), ()).is_some() {
            return Err(header_error(format!("column `{name}` appears twice")));
        }
        columns.push(column);
    }
    let has = |i: usize| columns.iter().any(|c| matches!(c, Column::Coefficient(j) if *j == i));
    let missing: Vec<&str> = (0..arkit::NAMES.len()).filter(|&i| !has(i)).map(|i| arkit::NAMES[i]).collect();
    if !missing.is_empty() {
        return Err(header_error(format!("missing ARKit column(s): {}", missing.join(", "))));
    }
    let heads = columns.iter().filter(|c| matches!(c, Column::Head(_))).count();
    if heads != 0 && heads != 3 {
        return Err(header_error("HeadYaw, HeadPitch and HeadRoll come together or not at all".to_string()));
    }
    let mut rows = Vec::new();
    for (line, row) in lines.filter(|(_, l)| !l.trim().is_empty()) {
        let fields: Vec<&str> = row.split(',').map(str::trim).collect();
        if fields.len() != names.len() {
            return Err(TakeError::Line {
                path: path.to_path_buf(),
                line,
                message: format!("{} fields for the header's {} columns", fields.len(), names.len()),
            });
        }
        let stamp = timecode(fields[0]).map_err(|m| cell(line, "Timecode", m))?;
        let count: usize =
            fields[1].parse().map_err(|_| cell(line, names[1], format!("`{}` is not a count", fields[1])))?;
        if count != names.len() - 2 {
            return Err(cell(line, names[1], format!("{count}, but the header has {} value columns", names.len() - 2)));
        }
        let mut coefficients = [0.0f32; 52];
        let mut head = [0.0f32; 3];
        for ((column, name), field) in columns.iter().zip(&names[2..]).zip(&fields[2..]) {
            let value: f32 = field.parse().map_err(|_| cell(line, name, format!("`{field}` is not a number")))?;
            match column {
                Column::Coefficient(i) => coefficients[*i] = coefficient(value).map_err(|m| cell(line, name, m))?,
                angle => {
                    if !(value.is_finite() && value.abs() <= std::f32::consts::PI) {
                        return Err(cell(line, name, format!("{value} is not an angle in radians within ±π")));
                    }
                    if let Column::Head(i) = angle {
                        head[*i] = value;
                    }
                }
            }
        }
        rows.push((line, stamp, coefficients, head));
    }
    if rows.is_empty() {
        return Err(TakeError::File { path: path.to_path_buf(), message: "no frames after the header".to_string() });
    }
    let max_frame = rows.iter().map(|(_, (_, f), _, _)| f.floor() as u32).max().unwrap_or(0);
    let spans_a_second = rows.first().map(|r| r.1 .0) != rows.last().map(|r| r.1 .0);
    let fps = fps.unwrap_or(if spans_a_second && rows.len() > max_frame as usize {
        (max_frame + 1) as f32
    } else {
        DEFAULT_FPS
    });
    let posed = heads == 3 && rows.iter().any(|r| r.3 != [0.0; 3]);
    let mut frames: Vec<TrackedFrame> = Vec::with_capacity(rows.len());
    let start = rows[0].1 .0 as f64 + rows[0].1 .1 / fps as f64;
    for (line, (seconds, frame), coefficients, head) in rows {
        if frame >= fps as f64 {
            return Err(cell(line, "Timecode", format!("frame {frame} does not exist at {fps} frames per second")));
        }
        let time = (seconds as f64 + frame / fps as f64 - start) as f32;
        if let Some(previous) = frames.last().filter(|p| time <= p.time) {
            return Err(cell(
                line,
                "Timecode",
                format!("time {time:.4} s does not increase (line {} is at {:.4} s)", previous.line, previous.time),
            ));
        }
        let head = posed.then(|| pose::from_yaw_pitch_roll(head[0], head[1], head[2]));
        frames.push(TrackedFrame { time, coefficients, head, line });
    }
    Ok(Take { path: path.to_path_buf(), fps, frames })
}

fn mediapipe_jsonl(path: &Path, text: &str) -> Result<Take, TakeError> {
    let mut frames: Vec<TrackedFrame> = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        if raw.trim().is_empty() {
            continue;
        }
        let cell = |column: &str, message: String| TakeError::Cell {
            path: path.to_path_buf(),
            line,
            column: column.to_string(),
            message,
        };
        let value: serde_json::Value = serde_json::from_str(raw).map_err(|e| TakeError::Line {
            path: path.to_path_buf(),
            line,
            message: format!("not JSON: {e}"),
        })?;
        let object = value.as_object().ok_or_else(|| TakeError::Line {
            path: path.to_path_buf(),
            line,
            message: "a frame is a JSON object {\"t\", \"blendshapes\", ...}".to_string(),
        })?;
        if let Some(key) =
            object.keys().find(|k| !["t", "blendshapes", "facialTransformationMatrix"].contains(&k.as_str()))
        {
            return Err(cell(key, "unknown key (a frame has t, blendshapes, facialTransformationMatrix)".to_string()));
        }
        let time = object
            .get("t")
            .and_then(serde_json::Value::as_f64)
            .filter(|t| t.is_finite())
            .ok_or_else(|| cell("t", "missing or not a finite number of seconds".to_string()))?
            as f32;
        if let Some(previous) = frames.last().filter(|p| time <= p.time) {
            return Err(cell(
                "t",
                format!("time {time} s does not increase (line {} is at {} s)", previous.line, previous.time),
            ));
        }
        let scores = object
            .get("blendshapes")
            .and_then(serde_json::Value::as_object)
            .ok_or_else(|| cell("blendshapes", "missing or not an object {categoryName: score}".to_string()))?;
        let mut coefficients = [0.0f32; 52];
        let mut found = [false; 52];
        for (name, score) in scores {
            if name == "_neutral" {
                continue;
            }
            let column = format!("blendshapes.{name}");
            let i = arkit::index(name)
                .filter(|_| name.starts_with(|c: char| c.is_ascii_lowercase()))
                .ok_or_else(|| cell(&column, "not an ARKit blendshape name".to_string()))?;
            let score = score.as_f64().ok_or_else(|| cell(&column, format!("{score} is not a number")))? as f32;
            coefficients[i] = coefficient(score).map_err(|m| cell(&column, m))?;
            found[i] = true;
        }
        let missing: Vec<&str> = (0..arkit::RIG_COEFFICIENTS).filter(|&i| !found[i]).map(|i| arkit::NAMES[i]).collect();
        if !missing.is_empty() {
            return Err(cell("blendshapes", format!("missing: {}", missing.join(", "))));
        }
        let head = match object.get("facialTransformationMatrix") {
            None | Some(serde_json::Value::Null) => None,
            Some(matrix) => Some(transformation(matrix).map_err(|m| cell("facialTransformationMatrix", m))?),
        };
        frames.push(TrackedFrame { time, coefficients, head, line });
    }
    let Some(first) = frames.first().map(|f| f.time) else {
        return Err(TakeError::File { path: path.to_path_buf(), message: "no frames".to_string() });
    };
    if frames.iter().any(|f| f.head.is_some()) && frames.iter().any(|f| f.head.is_none()) {
        let line = frames.iter().find(|f| f.head.is_none()).map_or(0, |f| f.line);
        return Err(TakeError::Cell {
            path: path.to_path_buf(),
            line,
            column: "facialTransformationMatrix".to_string(),
            message: "missing here but present on other frames (a take has a pose on every frame or none)".to_string(),
        });
    }
    frames.iter_mut().for_each(|f| f.time -= first);
    let mut steps: Vec<f32> = frames.windows(2).map(|w| w[1].time - w[0].time).collect();
    steps.sort_by(f32::total_cmp);
    let fps = steps.get(steps.len() / 2).map_or(DEFAULT_FPS, |median| 1.0 / median);
    Ok(Take { path: path.to_path_buf(), fps, frames })
}

/// The rotation of a row-major 4x4 facial transformation matrix.
fn transformation(matrix: &serde_json::Value) -> Result<Quat, String> {
    let rows = matrix.as_array().filter(|r| r.len() == 4).ok_or("expected 4 rows of 4 numbers")?;
    let mut m = [[0.0f32; 3]; 3];
    for (r, row) in rows.iter().enumerate() {
        let row = row.as_array().filter(|c| c.len() == 4).ok_or("expected 4 rows of 4 numbers")?;
        for (c, value) in row.iter().enumerate() {
            let v = value
                .as_f64()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("row {r} column {c}: {value} is not a finite number"))?;
            if r < 3 && c < 3 {
                m[r][c] = v as f32;
            }
        }
    }
    pose::from_matrix(m).ok_or_else(|| "its rotation block is singular or a reflection".to_string())
}
