//! A synthetic performance with known events (jaw opening, a blink, a smile, a brow raise, a
//! frown, head turns), written as a Live Link Face CSV or MediaPipe JSON lines: the demo's
//! take and the tests' ground truth (each event peaks at a known time).

use crate::arkit::{self, Coefficients};
use crate::pose;
use std::io::Write;
use std::path::Path;

pub const FPS: f32 = 60.0;
pub const SECONDS: f32 = 6.0;

/// An event: the coefficients it moves (name, peak value), when it peaks and how long it
/// takes to rise (a raised-cosine bump of this half width).
pub struct Event {
    pub name: &'static str,
    pub peak: f32,
    pub half_width: f32,
    pub coefficients: &'static [(&'static str, f32)],
}

pub const EVENTS: [Event; 5] = [
    Event { name: "jaw opening", peak: 1.0, half_width: 0.45, coefficients: &[("jawOpen", 0.6)] },
    Event {
        name: "blink",
        peak: 1.9,
        half_width: 0.15,
        coefficients: &[("eyeBlinkLeft", 1.0), ("eyeBlinkRight", 1.0)],
    },
    Event {
        name: "smile",
        peak: 2.75,
        half_width: 0.45,
        coefficients: &[("mouthSmileLeft", 0.9), ("mouthSmileRight", 0.9)],
    },
    Event {
        name: "brow raise",
        peak: 3.6,
        half_width: 0.35,
        coefficients: &[("browInnerUp", 0.9), ("browOuterUpLeft", 0.8), ("browOuterUpRight", 0.8)],
    },
    Event { name: "frown", peak: 4.3, half_width: 0.3, coefficients: &[("browDownLeft", 0.9), ("browDownRight", 0.9)] },
];

/// Head yaw: a turn to the character's left peaking at [`TURN_LEFT`] s, then to its right
/// at [`TURN_RIGHT`] s, ±[`TURN_RADIANS`].
pub const TURN_LEFT: f32 = 5.1;
pub const TURN_RIGHT: f32 = 5.7;
pub const TURN_RADIANS: f32 = 0.4;

fn bump(t: f32, centre: f32, half_width: f32) -> f32 {
    let x = (t - centre) / half_width;
    if x.abs() < 1.0 {
        0.5 * (1.0 + (std::f32::consts::PI * x).cos())
    } else {
        0.0
    }
}

/// One frame: its coefficients and head yaw/pitch/roll (radians).
pub fn frame(t: f32) -> (Coefficients, [f32; 3]) {
    let mut c = [0.0f32; 52];
    for event in &EVENTS {
        let b = bump(t, event.peak, event.half_width);
        for (name, value) in event.coefficients {
            if let Some(i) = arkit::index(name) {
                c[i] = c[i].max(b * value);
            }
        }
    }
    let turn =
        if (4.8..6.0).contains(&t) { TURN_RADIANS * (std::f32::consts::TAU * (t - 4.8) / 1.2).sin() } else { 0.0 };
    (c, [turn, 0.05 * turn, 0.0])
}

pub fn frames() -> impl Iterator<Item = (f32, Coefficients, [f32; 3])> {
    (0..(SECONDS * FPS) as usize).map(|i| {
        let t = i as f32 / FPS;
        let (c, head) = frame(t);
        (t, c, head)
    })
}

/// The Live Link Face app's column order (its CSV export), after `Timecode,BlendShapeCount`.
#[rustfmt::skip]
pub const LIVE_LINK_COLUMNS: [&str; 61] = [
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel",
    "MouthPucker", "MouthRight", "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft",
    "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft", "MouthPressRight",
    "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft",
    "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut", "HeadYaw", "HeadPitch", "HeadRoll",
    "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
];

/// Writes `frames` at `fps` as a Live Link Face CSV starting at timecode 01:02:03:00.
pub fn write_live_link_csv(
    path: &Path,
    fps: f32,
    frames: impl Iterator<Item = (f32, Coefficients, [f32; 3])>,
) -> std::io::Result<()> {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(out, "Timecode,BlendShapeCount,{}", LIVE_LINK_COLUMNS.join(","))?;
    for (i, (_, c, head)) in frames.enumerate() {
        let second = 3723 + i / fps as usize;
        let frame = i % fps as usize;
        write!(out, "{:02}:{:02}:{:02}:{frame:02}.000,61", second / 3600, second / 60 % 60, second % 60)?;
        for name in &LIVE_LINK_COLUMNS {
            let value = match arkit::index(name) {
                Some(k) => c[k],
                None => match *name {
                    "HeadYaw" => head[0],
                    "HeadPitch" => head[1],
                    "HeadRoll" => head[2],
                    _ => 0.0,
                },
            };
            write!(out, ",{value}")?;
        }
        writeln!(out)?;
    }
    out.flush()
}

/// Writes `frames` as MediaPipe FaceLandmarker JSON lines (`take.rs` documents the format),
/// the head as a facial transformation matrix at scale 1, 40 cm in front of the camera.
pub fn write_mediapipe_jsonl(
    path: &Path,
    frames: impl Iterator<Item = (f32, Coefficients, [f32; 3])>,
) -> std::io::Result<()> {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    for (t, c, head) in frames {
        let mut scores = serde_json::Map::new();
        scores.insert("_neutral".into(), 0.0.into());
        for (k, name) in arkit::NAMES[..arkit::RIG_COEFFICIENTS].iter().enumerate() {
            scores.insert(name.to_string(), c[k].into());
        }
        let q = pose::from_yaw_pitch_roll(head[0], head[1], head[2]);
        let columns = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]].map(|e| pose::rotate(q, e));
        let translation = [0.0, 0.0, -40.0];
        let matrix: Vec<Vec<f32>> = (0..4)
            .map(|r| {
                if r < 3 {
                    vec![columns[0][r], columns[1][r], columns[2][r], translation[r]]
                } else {
                    vec![0.0, 0.0, 0.0, 1.0]
                }
            })
            .collect();
        let line = serde_json::json!({"t": t, "blendshapes": scores, "facialTransformationMatrix": matrix});
        writeln!(out, "{line}")?;
    }
    out.flush()
}
