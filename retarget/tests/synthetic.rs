//! The synthetic take retargeted: at each event's known peak its vocabulary target rises and
//! the others stay low, at rest the face is the closed mouth, and the head pose follows the
//! take's yaw — for g_ψ and for the mapping alone.

use rhpipe_retarget::mlp::bundled_model_path;
use rhpipe_retarget::synthetic::{self, write_live_link_csv, TURN_LEFT, TURN_RADIANS, TURN_RIGHT};
use rhpipe_retarget::{perform, read_take, Mapping, Mlp, Options, Performance, Weighting};
use std::collections::BTreeMap;

/// The RegHead release's expressions and neutral (`rhpipe_stages::release::vocabulary`).
fn vocabulary() -> (Vec<String>, String) {
    let v = rhpipe_stages::release::vocabulary();
    (v.expressions, v.neutral)
}

fn performances() -> Vec<(&'static str, Performance)> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.csv");
    write_live_link_csv(&path, synthetic::FPS, synthetic::frames()).unwrap();
    let take = read_take(&path, None).unwrap();
    let (e, n) = vocabulary();
    let mapping = || Mapping::default_for(&e, &n).unwrap();
    let model = Mlp::load(&bundled_model_path(), &mapping().targets).unwrap();
    let options = Options { pose_zero: 0, smoothing: 0.0 };
    vec![
        ("mapping", perform(&take, &Weighting::Mapping(mapping()), options).unwrap()),
        ("g_psi", perform(&take, &Weighting::Model { mapping: mapping(), mlp: model }, options).unwrap()),
    ]
}

fn at(p: &Performance, seconds: f32) -> BTreeMap<&str, f32> {
    let frame = (seconds * synthetic::FPS).round() as usize;
    p.targets.iter().map(String::as_str).zip(p.weights[frame].iter().copied()).collect()
}

/// How closed the mouth is: every target but `halfo_m_o_e` has it closed, `halfo_m_o_e` half.
fn mouth_closure(w: &BTreeMap<&str, f32>) -> f32 {
    w.iter().map(|(t, v)| if *t == "halfo_m_o_e" { 0.5 * v } else { *v }).sum()
}

#[test]
fn each_event_raises_its_target_at_its_frame() {
    let expected = [
        ("blink", "close_m_close_e"),
        ("smile", "close_m_smile"),
        ("brow raise", "raise_eyebrows"),
        ("frown", "frown"),
    ];
    for (how, p) in performances() {
        let rest = at(&p, 0.2);
        assert!(mouth_closure(&rest) > 0.95, "{how}: at rest the lips are together: {rest:?}");
        assert!(rest.iter().filter(|(t, _)| **t != "close_m_o_e").all(|(_, v)| v.abs() < 0.1), "{how}: {rest:?}");
        let jaw = at(&p, synthetic::EVENTS[0].peak);
        assert!(mouth_closure(&jaw) < 0.15, "{how}: the jaw opens to the neutral's open mouth: {jaw:?}");
        for (event, target) in expected {
            let peak = synthetic::EVENTS.iter().find(|e| e.name == event).unwrap().peak;
            let w = at(&p, peak);
            assert!(w[target] > 0.75, "{how}, {event} at {peak} s: {target} {w:?}");
            for (other, v) in &w {
                if *other != target && *other != "close_m_o_e" {
                    assert!(v.abs() < 0.15, "{how}, {event}: {other} {v} ({w:?})");
                }
            }
            // Between events the target is back down.
            assert!(at(&p, 0.2)[target].abs() < 0.1 && at(&p, 5.95)[target].abs() < 0.1, "{how}: {target}");
        }
    }
}

#[test]
fn the_head_pose_follows_the_take_s_yaw() {
    for (how, p) in performances() {
        let rotations = p.rotations.as_ref().expect("the take has head angles");
        let angle_about_y = |seconds: f32| {
            let q = rotations[(seconds * synthetic::FPS).round() as usize];
            2.0 * q[1].atan2(q[3])
        };
        assert!(angle_about_y(0.5).abs() < 1e-6, "{how}: the zero frame's pose");
        assert!((angle_about_y(TURN_LEFT) - TURN_RADIANS).abs() < 0.02, "{how}: {}", angle_about_y(TURN_LEFT));
        assert!((angle_about_y(TURN_RIGHT) + TURN_RADIANS).abs() < 0.02, "{how}: {}", angle_about_y(TURN_RIGHT));
    }
}

#[test]
fn smoothing_delays_and_softens_a_blink() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.csv");
    write_live_link_csv(&path, synthetic::FPS, synthetic::frames()).unwrap();
    let take = read_take(&path, None).unwrap();
    let (e, n) = vocabulary();
    let weighting = Weighting::Mapping(Mapping::default_for(&e, &n).unwrap());
    let sharp = perform(&take, &weighting, Options { pose_zero: 0, smoothing: 0.0 }).unwrap();
    let smooth = perform(&take, &weighting, Options { pose_zero: 0, smoothing: 0.05 }).unwrap();
    let blink = sharp.targets.iter().position(|t| t == "close_m_close_e").unwrap();
    let peak = |p: &Performance| p.weights.iter().map(|w| w[blink]).fold(f32::MIN, f32::max);
    assert!(peak(&smooth) < peak(&sharp) && peak(&smooth) > 0.5 * peak(&sharp));
    assert!(perform(&take, &weighting, Options { pose_zero: 360, smoothing: 0.0 }).is_err());
}
