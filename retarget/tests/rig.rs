//! The bundled human rig and the geometric consistency loss; the committed g_ψ against the
//! mapping alone on held-out coefficient vectors.

use rhpipe_retarget::arkit::{self, RIG_COEFFICIENTS};
use rhpipe_retarget::rig::{bundled_rig_path, HumanRig};
use rhpipe_retarget::samples::{samples, HELD_OUT_STREAM};
use rhpipe_retarget::{mlp, score, Mapping, Mlp, Weighting};

/// The RegHead release's expressions and neutral (`rhpipe_stages::release::vocabulary`).
fn vocabulary() -> (Vec<String>, String) {
    let v = rhpipe_stages::release::vocabulary();
    (v.expressions, v.neutral)
}

#[test]
fn the_bundled_rig_is_ict_with_arkit_s_shapes() {
    let rig = HumanRig::load(&bundled_rig_path()).unwrap();
    assert_eq!(rig.base.positions.len(), 11_248);
    assert_eq!(rig.deltas.len(), RIG_COEFFICIENTS);
    let longest = |name: &str| {
        let d = &rig.deltas[arkit::index(name).unwrap()];
        d.iter().map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()).fold(0.0f32, f32::max)
    };
    // The rig's README: jawOpen up to 4.2 cm, mouthSmileLeft 1.6, eyeBlinkLeft 1.0.
    assert!((longest("jawOpen") - 4.2).abs() < 0.1, "{}", longest("jawOpen"));
    assert!((longest("mouthSmileLeft") - 1.6).abs() < 0.1);
    assert!((longest("eyeBlinkLeft") - 1.0).abs() < 0.1);
}

#[test]
fn the_gram_form_is_the_mean_squared_vertex_distance() {
    let rig = HumanRig::load(&bundled_rig_path()).unwrap();
    let gram = rig.gram();
    let (e, n) = vocabulary();
    let mapping = Mapping::default_for(&e, &n).unwrap();
    for (k, w) in samples(11, 5, 6).iter().enumerate() {
        let alpha: Vec<f32> = (0..mapping.targets.len()).map(|t| ((t + k) % 3) as f32 * 0.3 - 0.2).collect();
        let human = rig.drive(w);
        let mut exemplar = mapping.neutral_exemplar;
        for (t, a) in alpha.iter().enumerate() {
            for i in 0..52 {
                exemplar[i] += a * (mapping.target_exemplars[t][i] - mapping.neutral_exemplar[i]);
            }
        }
        let character = rig.drive(&exemplar);
        let direct: f64 = human
            .iter()
            .zip(&character)
            .map(|(a, b)| (0..3).map(|c| ((a[c] - b[c]) as f64).powi(2)).sum::<f64>())
            .sum::<f64>()
            / human.len() as f64;
        let via_gram = gram.consistency(&mapping, w, &alpha);
        assert!((direct - via_gram).abs() <= 1e-4 * direct.max(1e-3), "{direct} vs {via_gram}");
    }
}

#[test]
fn the_committed_model_is_more_consistent_than_the_mapping_alone() {
    let rig = HumanRig::load(&bundled_rig_path()).unwrap();
    let gram = rig.gram();
    let (e, n) = vocabulary();
    let mapping = Mapping::default_for(&e, &n).unwrap();
    let model = Mlp::load(&mlp::bundled_model_path(), &mapping.targets).unwrap();
    let held_out = samples(7, HELD_OUT_STREAM, 4000);
    let by_mapping = score(&Weighting::Mapping(Mapping::default_for(&e, &n).unwrap()), &mapping, &gram, &held_out);
    let by_model = score(
        &Weighting::Model { mapping: Mapping::default_for(&e, &n).unwrap(), mlp: model },
        &mapping,
        &gram,
        &held_out,
    );
    assert!(by_model.consistency < 0.9 * by_mapping.consistency, "g_psi {by_model:?} vs the mapping {by_mapping:?}");
    // Still the mapping's semantics: close to the teacher.
    assert!(by_model.teacher_mse < 0.02, "{by_model:?}");
}
