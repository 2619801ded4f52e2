//! The tracker readers: the synthetic take through both formats, and every malformed input
//! with the message that names its file, line and column.

use rhpipe_retarget::arkit;
use rhpipe_retarget::synthetic::{self, write_live_link_csv, write_mediapipe_jsonl};
use rhpipe_retarget::take::{read_take, TakeError};
use std::path::{Path, PathBuf};

fn live_link(dir: &Path) -> PathBuf {
    let path = dir.join("take.csv");
    write_live_link_csv(&path, synthetic::FPS, synthetic::frames()).unwrap();
    path
}

/// The CSV with line `line` (1-based) edited by `edit`.
fn edited(dir: &Path, name: &str, edit: impl Fn(usize, &str) -> Option<String>) -> PathBuf {
    let text = std::fs::read_to_string(live_link(dir)).unwrap();
    let lines: Vec<String> = text.lines().enumerate().filter_map(|(i, l)| edit(i + 1, l)).collect();
    let path = dir.join(name);
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    path
}

fn error(path: &Path) -> String {
    match read_take(path, None) {
        Ok(_) => panic!("{} was read", path.display()),
        Err(e) => e.to_string(),
    }
}

/// Replaces field `column` (0-based) of a CSV line.
fn set_field(line: &str, column: usize, value: &str) -> String {
    let mut fields: Vec<&str> = line.split(',').collect();
    fields[column] = value;
    fields.join(",")
}

fn column_of(name: &str) -> usize {
    2 + synthetic::LIVE_LINK_COLUMNS.iter().position(|c| *c == name).unwrap()
}

#[test]
fn both_formats_read_the_same_performance() {
    let dir = tempfile::tempdir().unwrap();
    let csv = read_take(&live_link(dir.path()), None).unwrap();
    let jsonl_path = dir.path().join("take.jsonl");
    write_mediapipe_jsonl(&jsonl_path, synthetic::frames()).unwrap();
    let jsonl = read_take(&jsonl_path, None).unwrap();
    assert_eq!(csv.frames.len(), 360);
    assert_eq!(csv.fps, 60.0, "the timecodes' frame field wraps at 60");
    assert!((jsonl.fps - 60.0).abs() < 0.01);
    let jaw = arkit::index("jawOpen").unwrap();
    for (a, b) in csv.frames.iter().zip(&jsonl.frames) {
        assert!((a.time - b.time).abs() < 1e-4, "{} vs {}", a.time, b.time);
        for k in 0..arkit::RIG_COEFFICIENTS {
            assert!((a.coefficients[k] - b.coefficients[k]).abs() < 1e-6);
        }
        let (qa, qb) = (a.head.unwrap(), b.head.unwrap());
        let dot: f32 = qa.iter().zip(qb).map(|(x, y)| x * y).sum();
        assert!(dot.abs() > 1.0 - 1e-5, "line {}: {qa:?} vs {qb:?}", a.line);
    }
    assert!((csv.frames[60].coefficients[jaw] - 0.6).abs() < 1e-6);
    // The take's first line is the header: frame i is on line i + 2.
    assert_eq!(csv.frames[10].line, 12);
}

#[test]
fn a_take_with_its_head_angles_all_zero_has_no_pose_and_fps_is_a_parameter() {
    let dir = tempfile::tempdir().unwrap();
    let path = edited(dir.path(), "still.csv", |n, l| {
        Some(if n == 1 {
            l.to_string()
        } else {
            ["HeadYaw", "HeadPitch", "HeadRoll"].iter().fold(l.to_string(), |l, h| set_field(&l, column_of(h), "0"))
        })
    });
    let take = read_take(&path, None).unwrap();
    assert!(take.frames.iter().all(|f| f.head.is_none()));
    // Under a second the timecodes cannot show the rate: the default, or the parameter.
    let short = edited(dir.path(), "short.csv", |n, l| (n <= 31).then(|| l.to_string()));
    assert_eq!(read_take(&short, None).unwrap().fps, 60.0);
    let at_30 = read_take(&short, Some(30.0)).unwrap();
    assert!((at_30.frames[29].time - 29.0 / 30.0).abs() < 1e-6);
    let message = read_take(&path, Some(30.0)).err().unwrap().to_string();
    assert!(
        message.contains("line 32, column `Timecode`: frame 30 does not exist at 30 frames per second"),
        "{message}"
    );
}

#[test]
fn blendshape_count_may_be_spelled_as_some_tools_do() {
    let dir = tempfile::tempdir().unwrap();
    let path = edited(dir.path(), "b.csv", |n, l| {
        Some(if n == 1 { l.replace("BlendShapeCount", "BlendshapeCount") } else { l.to_string() })
    });
    assert_eq!(read_take(&path, None).unwrap().frames.len(), 360);
}

#[test]
fn malformed_live_link_takes_name_the_file_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let jaw = column_of("JawOpen");
    let cases: Vec<(PathBuf, &str)> = vec![
        (
            edited(d, "unknown.csv", |n, l| {
                Some(if n == 1 { l.replace("MouthClose", "MouthShut") } else { l.to_string() })
            }),
            "unknown.csv, line 1: unknown column `MouthShut`",
        ),
        (
            edited(d, "missing.csv", |_, l| {
                let mut f: Vec<&str> = l.split(',').collect();
                f.remove(jaw);
                f[1] = if f[1] == "61" { "60" } else { f[1] };
                Some(f.join(","))
            }),
            "missing.csv, line 1: missing ARKit column(s): jawOpen",
        ),
        (
            edited(d, "text.csv", |n, l| Some(if n == 5 { set_field(l, jaw, "open") } else { l.to_string() })),
            "text.csv, line 5, column `JawOpen`: `open` is not a number",
        ),
        (
            edited(d, "nan.csv", |n, l| Some(if n == 6 { set_field(l, jaw, "NaN") } else { l.to_string() })),
            "nan.csv, line 6, column `JawOpen`: NaN is not a finite number",
        ),
        (
            edited(d, "range.csv", |n, l| Some(if n == 7 { set_field(l, jaw, "1.5") } else { l.to_string() })),
            "range.csv, line 7, column `JawOpen`: 1.5 is outside ARKit's coefficient range [0, 1]",
        ),
        (
            edited(d, "angle.csv", |n, l| {
                Some(if n == 8 { set_field(l, column_of("HeadYaw"), "45") } else { l.to_string() })
            }),
            "angle.csv, line 8, column `HeadYaw`: 45 is not an angle in radians within ±π",
        ),
        (
            edited(d, "time.csv", |n, l| Some(if n == 9 { set_field(l, 0, "01:02:03:02.000") } else { l.to_string() })),
            "time.csv, line 9, column `Timecode`: time 0.0333 s does not increase (line 8 is at 0.1000 s)",
        ),
        (
            edited(d, "timecode.csv", |n, l| Some(if n == 4 { set_field(l, 0, "1:02:03") } else { l.to_string() })),
            "timecode.csv, line 4, column `Timecode`: `1:02:03` is not a timecode HH:MM:SS:FF.fff",
        ),
        (
            edited(d, "fields.csv", |n, l| {
                Some(if n == 3 { l.rsplit_once(',').unwrap().0.to_string() } else { l.to_string() })
            }),
            "fields.csv, line 3: 62 fields for the header's 63 columns",
        ),
        (
            edited(d, "count.csv", |n, l| Some(if n == 3 { set_field(l, 1, "x") } else { l.to_string() })),
            "count.csv, line 3, column `BlendShapeCount`: `x` is not a count",
        ),
        (
            edited(d, "header.csv", |n, l| {
                Some(if n == 1 { l.replacen("Timecode", "Time", 1) } else { l.to_string() })
            }),
            "header.csv, line 1: a Live Link Face header starts `Timecode,BlendShapeCount,`",
        ),
        (
            edited(d, "twice.csv", |n, l| {
                Some(if n == 1 { l.replace("MouthClose", "JawOpen") } else { l.to_string() })
            }),
            "twice.csv, line 1: column `JawOpen` appears twice",
        ),
    ];
    for (path, expected) in cases {
        let message = error(&path);
        assert!(message.contains(expected), "{}:\n  got      {message}\n  expected {expected}", path.display());
    }
    let only_header = edited(d, "empty.csv", |n, l| (n == 1).then(|| l.to_string()));
    assert!(error(&only_header).contains("no frames after the header"));
}

#[test]
fn malformed_mediapipe_takes_name_the_file_line_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.jsonl");
    write_mediapipe_jsonl(&good, synthetic::frames().take(20)).unwrap();
    let text = std::fs::read_to_string(&good).unwrap();
    let with_line = |name: &str, line: usize, edit: &dyn Fn(&mut serde_json::Value)| {
        let lines: Vec<String> = text
            .lines()
            .enumerate()
            .map(|(i, l)| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                if i + 1 == line {
                    edit(&mut v);
                }
                v.to_string()
            })
            .collect();
        let path = dir.path().join(name);
        std::fs::write(&path, lines.join("\n")).unwrap();
        path
    };
    let cases: Vec<(PathBuf, &str)> =
        vec![
        (with_line("nan.jsonl", 3, &|v| v["blendshapes"]["jawOpen"] = "NaN".into()),
            "nan.jsonl, line 3, column `blendshapes.jawOpen`: \"NaN\" is not a number"),
        (with_line("range.jsonl", 4, &|v| v["blendshapes"]["eyeBlinkLeft"] = (-0.5).into()),
            "range.jsonl, line 4, column `blendshapes.eyeBlinkLeft`: -0.5 is outside ARKit's coefficient range [0, 1]"),
        (with_line("unknown.jsonl", 5, &|v| v["blendshapes"]["jawOpenWide"] = 0.1.into()),
            "unknown.jsonl, line 5, column `blendshapes.jawOpenWide`: not an ARKit blendshape name"),
        (with_line("missing.jsonl", 6, &|v| { v["blendshapes"].as_object_mut().unwrap().remove("mouthPucker"); }),
            "missing.jsonl, line 6, column `blendshapes`: missing: mouthPucker"),
        (with_line("time.jsonl", 7, &|v| v["t"] = 0.0.into()),
            "time.jsonl, line 7, column `t`: time 0 s does not increase"),
        (with_line("matrix.jsonl", 8, &|v| v["facialTransformationMatrix"] = serde_json::json!([[1, 0], [0, 1]])),
            "matrix.jsonl, line 8, column `facialTransformationMatrix`: expected 4 rows of 4 numbers"),
        (with_line("nopose.jsonl", 9, &|v| { v.as_object_mut().unwrap().remove("facialTransformationMatrix"); }),
            "nopose.jsonl, line 9, column `facialTransformationMatrix`: missing here but present on other frames"),
        (with_line("key.jsonl", 2, &|v| v["landmarks"] = serde_json::json!([])),
            "key.jsonl, line 2, column `landmarks`: unknown key"),
    ];
    for (path, expected) in cases {
        let message = error(&path);
        assert!(message.contains(expected), "{}:\n  got      {message}\n  expected {expected}", path.display());
    }
    let broken = dir.path().join("broken.jsonl");
    std::fs::write(&broken, text.lines().take(2).collect::<Vec<_>>().join("\n") + "\n{\"t\": 1.0,").unwrap();
    assert!(error(&broken).contains("broken.jsonl, line 3: not JSON"));
    assert!(matches!(read_take(&dir.path().join("take.txt"), None), Err(TakeError::File { .. })));
}
