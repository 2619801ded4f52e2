//! The network and its training on a tiny synthetic identity: a textured sphere whose
//! target expression is the sphere moved, its pattern moving with it.

use rhpipe_geometry::voxel::{self, voxelize};
use rhpipe_geometry::{shapes, Mesh, Vec3};
use rhpipe_reghead::neighbourhood::TokenField;
use rhpipe_reghead::network::{anchor_graph, NeutralSide, RegHead};
use rhpipe_reghead::training::{infer, IdentityData, Shape, Trainer, TrainingSet};
use rhpipe_reghead::{ModelConfig, RegHeadError, SurfaceDistance, TrainConfig};
use std::path::Path;
use tch::Device;

/// Albedo and an "eye" label painted on the surface, so the features say where it went.
fn paint(p: Vec3) -> ([f32; 3], f32) {
    let r = 0.5 + 0.5 * (12.0 * p[0]).sin();
    let g = 0.5 + 0.5 * (9.0 * p[1] + 1.0).cos();
    ([r, g, 0.3], if p[0] > 0.15 && p[1] > 0.0 { 1.0 } else { 0.0 })
}

/// Tokens of `mesh`, painted as the neutral was at `p - moved`.
fn tokens(mesh: &Mesh, moved: Vec3) -> TokenField {
    let pairs = voxelize(&mesh.positions, &mesh.triangles);
    let mut voxels: Vec<u32> = pairs.iter().map(|(v, _)| *v).collect();
    voxels.dedup();
    let (mut features, mut seg) = (Vec::new(), Vec::new());
    for v in &voxels {
        let c = voxel::centre(*v);
        let (rgb, eye) = paint([c[0] - moved[0], c[1] - moved[1], c[2] - moved[2]]);
        // The sphere is centred where it moved to: its normal is the direction from there.
        let n = rhpipe_geometry::mesh::normalize(rhpipe_geometry::mesh::sub(c, moved));
        features.extend([1.0, n[0], n[1], n[2], rgb[0], rgb[1], rgb[2], 0.0]);
        seg.extend([eye, 0.0]);
    }
    TokenField::new(&voxels, &features, &seg, true)
}

fn identity(name: &str, shift: Vec3) -> IdentityData {
    let neutral = shapes::icosphere([0.0; 3], 0.3, 3);
    let mut target = neutral.clone();
    target.positions.iter_mut().for_each(|p| *p = [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]);
    IdentityData {
        identity: name.into(),
        neutral_field: tokens(&neutral, [0.0; 3]),
        targets: vec![("moved".into(), target.clone(), tokens(&target, shift))],
        neutral,
    }
}

fn small() -> TrainConfig {
    TrainConfig {
        model: ModelConfig { width: 32, heads: 2, global_tokens: 256, ..ModelConfig::default() },
        steps: 12,
        anchors: 200,
        queries: 1500,
        target_points: 1500,
        views: 2,
        image_size: 32,
        ..TrainConfig::default()
    }
}

/// A run with no checkpoint to resume (none under `dir`), trained on `identity`.
fn fresh<'a>(config: &'a TrainConfig, identity: &str, dir: &Path) -> Result<Trainer<'a>, RegHeadError> {
    Trainer::new(config, vec![identity.into()], "fresh".into(), &dir.join("none"), Device::Cpu)
}

#[test]
fn a_few_steps_lower_the_loss() {
    tch::set_num_threads(2);
    let set = [identity("a", [0.05, 0.02, 0.0])];
    let config = small();
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = fresh(&config, "a", dir.path()).unwrap();
    let first = trainer.step(&set[..]).unwrap();
    let mut last = Vec::new();
    for _ in 1..config.steps {
        last.push(trainer.step(&set[..]).unwrap().loss);
    }
    let tail = last[last.len() - 3..].iter().sum::<f64>() / 3.0;
    assert!(tail < 0.9 * first.loss, "loss {} -> {tail} ({last:?})", first.loss);
}

#[test]
fn a_network_with_both_matchers_off_is_refused_rather_than_trained() {
    // Its loss has no graph: libtorch's backward of it crashed the process.
    let off = ModelConfig { global_matcher: false, local_matcher: false, ..small().model };
    let config = TrainConfig { model: off, ..small() };
    let dir = tempfile::tempdir().unwrap();
    let error = fresh(&config, "a", dir.path()).err().expect("refused");
    assert!(matches!(error, RegHeadError::NothingToTrain), "{error}");
    assert!(error.to_string().contains("global_matcher and local_matcher"), "{error}");
    // Either one alone trains.
    let set = [identity("a", [0.05, 0.02, 0.0])];
    for (global_matcher, local_matcher) in [(true, false), (false, true)] {
        let model = ModelConfig { global_matcher, local_matcher, ..small().model };
        let config = TrainConfig { model, ..small() };
        let step = fresh(&config, "a", dir.path()).unwrap().step(&set[..]).unwrap();
        assert!(step.loss.is_finite());
    }
}

#[test]
fn the_surface_term_joins_the_training_loss_when_weighted() {
    tch::set_num_threads(1);
    let set = [identity("a", [0.05, 0.02, 0.0])];
    let dir = tempfile::tempdir().unwrap();
    let step = |config: &TrainConfig| {
        let mut trainer = fresh(config, "a", dir.path()).unwrap();
        trainer.step(&set[..]).unwrap()
    };
    let off = step(&small());
    let on = step(&TrainConfig { lambda_surface: 10.0, ..small() });
    assert_eq!(off.surface, None);
    let surface = on.surface.expect("the term is recorded");
    // The same draws: the same other terms, the total raised by the weighted term.
    assert_eq!((on.rgb, on.seg, on.coarse), (off.rgb, off.seg, off.coarse));
    assert!((on.loss - off.loss - 10.0 * surface).abs() < 1e-6, "{} {} {surface}", on.loss, off.loss);
    // To the planes: the same matches, each query's squared distance at most the point's.
    let planes = step(&TrainConfig { lambda_surface: 10.0, surface_distance: SurfaceDistance::Plane, ..small() });
    let to_planes = planes.surface.expect("the term is recorded");
    assert_eq!((planes.rgb, planes.seg, planes.coarse), (off.rgb, off.seg, off.coarse));
    assert!(to_planes > 0.0 && to_planes < surface, "{to_planes} {surface}");
}

#[test]
fn a_fine_tune_starts_from_its_weights_and_remembers_what_they_were_trained_on() {
    tch::set_num_threads(1);
    let set = [identity("a", [0.04, 0.0, 0.0])];
    let dir = tempfile::tempdir().unwrap();
    let first = small();
    let init = dir.path().join("first.safetensors");
    let mut trainer = fresh(&first, "a", dir.path()).unwrap();
    trainer.step(&set[..]).unwrap();
    trainer.checkpoint(&init).unwrap();
    let tuned = TrainConfig { init: Some(init.clone()), seed: 9, ..small() };
    let fine = fresh(&tuned, "b", dir.path()).unwrap();
    // The initial weights, not seed 9's; a fresh optimiser; both runs' identities.
    assert_eq!(fine.step_count(), 0);
    for (name, value) in &trainer.model.params.tensors {
        assert!(fine.model.params.tensors[name].equal(value), "{name}");
    }
    assert_eq!(fine.identities, ["b", "a"]);
    // Weights of another network shape are refused, saying which.
    let wider = TrainConfig { model: ModelConfig { width: 16, ..tuned.model.clone() }, ..tuned.clone() };
    let refused = fresh(&wider, "b", dir.path());
    let message = refused.err().expect("another shape").to_string();
    assert!(message.contains("first.safetensors") && message.contains("train.init"), "{message}");
}

#[test]
fn training_with_the_next_step_prepared_beside_takes_the_steps_one_by_one_takes() {
    tch::set_num_threads(1);
    let set = [identity("a", [0.04, 0.0, 0.0]), identity("b", [0.0, 0.03, 0.0])];
    let config = small();
    let dir = tempfile::tempdir().unwrap();
    let mut one_by_one = fresh(&config, "a", dir.path()).unwrap();
    for _ in 0..4 {
        one_by_one.step(&set[..]).unwrap();
    }
    let mut prefetching = fresh(&config, "a", dir.path()).unwrap();
    let mut seen = Vec::new();
    prefetching
        .train(&set[..], 4, |trainer, record| -> Result<(), RegHeadError> {
            seen.push((record.step, trainer.step_count()));
            Ok(())
        })
        .unwrap();
    assert_eq!(seen, [(1, 1), (2, 2), (3, 3), (4, 4)]);
    let losses = |t: &Trainer| t.curve.iter().map(|r| (r.loss, r.rgb, r.seg, r.coarse)).collect::<Vec<_>>();
    assert_eq!(losses(&prefetching), losses(&one_by_one), "bit for bit");
    for (name, value) in &one_by_one.model.params.tensors {
        assert!(prefetching.model.params.tensors[name].equal(value), "{name}");
    }
    // An error of the caller's stops the run there.
    let mut stopped = fresh(&config, "a", dir.path()).unwrap();
    let err = stopped.train(&set[..], 4, |t, _| if t.step_count() == 2 { Err(RegHeadError::NoCuda) } else { Ok(()) });
    assert!(err.is_err() && stopped.step_count() == 2);
    // A step whose identity does not read fails as it does one by one, after the caller
    // has seen every step before it (its inputs were read during the step before).
    let failing = Unreadable { set: &set[..], bad: 0 };
    let mut one_by_one = fresh(&config, "a", dir.path()).unwrap();
    while one_by_one.step(&failing).is_ok() {}
    let good = one_by_one.step_count();
    assert!(good > 0 && good < config.steps, "identity a is drawn within the run, after the first step ({good})");
    let mut prefetching = fresh(&config, "a", dir.path()).unwrap();
    let mut seen = 0;
    let err = prefetching.train(&failing, config.steps, |_, _| -> Result<(), RegHeadError> {
        seen += 1;
        Ok(())
    });
    assert!(err.unwrap_err().to_string().contains("identity a"));
    assert_eq!((seen, prefetching.step_count()), (good, good));
}

/// A set whose identity `bad` does not read.
struct Unreadable<'a> {
    set: &'a [IdentityData],
    bad: usize,
}

impl TrainingSet for Unreadable<'_> {
    fn len(&self) -> usize {
        self.set.len()
    }
    fn name(&self, i: usize) -> &str {
        self.set.name(i)
    }
    fn targets(&self, i: usize) -> usize {
        self.set.targets(i)
    }
    fn neutral(&self, i: usize) -> Result<Shape<'_>, RegHeadError> {
        match i == self.bad {
            true => Err(RegHeadError::Data(format!("identity {} does not read", self.set.name(i)).into())),
            false => self.set.neutral(i),
        }
    }
    fn target(&self, i: usize, t: usize) -> Result<Shape<'_>, RegHeadError> {
        self.set.target(i, t)
    }
}

#[test]
fn a_resumed_run_takes_the_same_next_step() {
    tch::set_num_threads(1);
    let set = [identity("a", [0.04, 0.0, 0.0]), identity("b", [0.0, 0.03, 0.0])];
    let config = small();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run").join("checkpoint.safetensors");
    let mut straight = Trainer::new(&config, vec!["a".into(), "b".into()], "fp".into(), &path, Device::Cpu).unwrap();
    for _ in 0..3 {
        straight.step(&set[..]).unwrap();
    }
    // A value serde_json's default float parser reads back one ulp off (seen in a resumed
    // run's learning curve).
    straight.curve[0].loss = f64::from_bits(0x4039_7b8f_cd4f_1335);
    straight.checkpoint(&path).unwrap();
    let expected = straight.step(&set[..]).unwrap();
    // "Killed" after the checkpoint: a new process picks it up.
    let mut resumed = Trainer::new(&config, vec!["a".into(), "b".into()], "fp".into(), &path, Device::Cpu).unwrap();
    assert_eq!(resumed.step_count(), 3);
    let again = resumed.step(&set[..]).unwrap();
    assert_eq!(
        (again.step, again.loss, again.rgb, again.coarse),
        (expected.step, expected.loss, expected.rgb, expected.coarse)
    );
    assert_eq!(resumed.curve.len(), 4);
    // The curve read back from the checkpoint is the one written, to the last bit (the
    // `train` table of a resumed run is the uninterrupted run's): serde_json's
    // `float_roundtrip`.
    assert_eq!(resumed.curve[..3], straight.curve[..3]);
    // Another run's checkpoint (other fingerprint) is not resumed.
    let other = Trainer::new(&config, vec!["a".into()], "other".into(), &path, Device::Cpu).unwrap();
    assert_eq!(other.step_count(), 0);
}

/// The published weights keep the curve every `PUBLISHED_CURVE_EVERY` steps, at the scored
/// steps and at the last; the checkpoint keeps all of it.
#[test]
fn the_published_curve_is_thinned_and_the_checkpoints_is_whole() {
    use rhpipe_reghead::training::PUBLISHED_CURVE_EVERY;
    tch::set_num_threads(1);
    let set = [identity("a", [0.04, 0.0, 0.0])];
    let config = small();
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = fresh(&config, "a", dir.path()).unwrap();
    for _ in 0..PUBLISHED_CURVE_EVERY + 3 {
        trainer.step(&set[..]).unwrap();
    }
    trainer.curve[2].validation =
        Some(rhpipe_reghead::ValidationScores { gt_error: None, psnr: Some(20.0), chamfer: None, depth_error: None });
    let steps = |meta: rhpipe_reghead::checkpoint::CheckpointMeta| -> Vec<u64> {
        meta.training["curve"].as_array().unwrap().iter().map(|r| r["step"].as_u64().unwrap()).collect()
    };
    let every = PUBLISHED_CURVE_EVERY as u64;
    assert_eq!(steps(trainer.published_meta()), vec![3, every, every + 3]);
    assert_eq!(steps(trainer.meta()), (1..=every + 3).collect::<Vec<_>>());
}

#[test]
fn inference_is_deterministic_and_the_switches_do_what_they_say() {
    tch::set_num_threads(2);
    let data = identity("a", [0.05, 0.0, 0.0]);
    let anchors: Vec<Vec3> = rhpipe_motion::SurfaceSampler::new(&data.neutral)
        .sample(300, &mut rhpipe_geometry::rng::Rng::new(3, 0))
        .iter()
        .map(|s| s.position)
        .collect();
    let graph = anchor_graph(&anchors, 8);
    let neutral = NeutralSide { anchors: &anchors, field: &data.neutral_field };
    let target = &data.targets[0].2;
    let mut model = RegHead::new(ModelConfig { width: 32, heads: 2, ..ModelConfig::default() }, 5, Device::Cpu);
    // Untrained: the heads and gates are zero, so every transform is the identity.
    let untrained = infer(&model, &neutral, &graph, target, &mut rhpipe_geometry::rng::Rng::new(1, 1));
    assert!(untrained.iter().all(|t| t.translation == [0.0; 3] && t.scale == 1.0));
    // Give the heads weights (as training would) and compare the switches.
    tch::no_grad(|| {
        for (name, p) in model.params.tensors.iter_mut() {
            if name.contains("head.1") || name.contains("gate") {
                let _ = p.uniform_(-0.5, 0.5);
            }
        }
    });
    let run = |m: &RegHead| {
        let global = target.draw_global(m.config.global_tokens, &mut rhpipe_geometry::rng::Rng::new(1, 1));
        tch::no_grad(|| {
            let p = m.forward(&neutral, target, &global, &graph);
            (p.coarse.to_similarities(), p.transforms.to_similarities())
        })
    };
    let (coarse, full) = run(&model);
    assert_eq!(run(&model), (coarse.clone(), full.clone()), "inference is deterministic on CPU");
    assert_ne!(coarse, full, "the local matcher adds a residual");
    let no_local = RegHead::from_params(
        ModelConfig { local_matcher: false, ..model.config.clone() },
        rhpipe_reghead::params::Params {
            tensors: model.params.tensors.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect(),
        },
    );
    let (c, f) = run(&no_local);
    assert_eq!(c, coarse);
    assert_eq!(f, c, "without the local matcher the residual is the identity");
    let no_global = RegHead::from_params(
        ModelConfig { global_matcher: false, ..model.config.clone() },
        rhpipe_reghead::params::Params {
            tensors: model.params.tensors.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect(),
        },
    );
    let (c, _) = run(&no_global);
    assert!(
        c.iter().all(|t| *t == rhpipe_motion::PivotedSimilarity::IDENTITY),
        "without the global matcher the coarse transform is the identity"
    );
}

/// `train.lpips_weights`: the LPIPS term joins the loss with its weight, its gradient moves
/// the network (the next step differs from the run without it), and a bad file is named.
#[test]
fn lpips_joins_the_training_loss_when_weights_are_set() {
    tch::set_num_threads(1);
    let set = [identity("a", [0.05, 0.02, 0.0])];
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden/lpips_alex_rand_seed0.safetensors");
    let (plain, with) = (small(), TrainConfig { lpips_weights: Some(weights), lambda_lpips: 0.5, ..small() });
    let dir = tempfile::tempdir().unwrap();
    let mut a = fresh(&plain, "a", dir.path()).unwrap();
    let mut b = fresh(&with, "a", dir.path()).unwrap();
    let (first_a, first_b) = (a.step(&set[..]).unwrap(), b.step(&set[..]).unwrap());
    let lpips = first_b.lpips.expect("the term is recorded");
    assert!(first_a.lpips.is_none() && lpips > 0.0 && lpips.is_finite(), "{first_b:?}");
    assert_eq!(
        (first_a.rgb, first_a.seg, first_a.coarse),
        (first_b.rgb, first_b.seg, first_b.coarse),
        "same draws, same network"
    );
    assert!((first_b.loss - (first_a.loss + 0.5 * lpips)).abs() < 1e-6, "{first_a:?} {first_b:?}");
    let (second_a, second_b) = (a.step(&set[..]).unwrap(), b.step(&set[..]).unwrap());
    assert_ne!(second_a.rgb, second_b.rgb, "the LPIPS gradient changed the update");
    let broken = TrainConfig { lpips_weights: Some(dir.path().join("missing.safetensors")), ..small() };
    let error = fresh(&broken, "a", dir.path()).err().expect("a missing file is an error").to_string();
    assert!(error.contains("train.lpips_weights") && error.contains("missing.safetensors"), "{error}");
}

/// The step at the committed training configuration's shapes (K = 1000, N = 6000, 6000
/// target points, 3 targets, 2 views of 64², `TrainConfig::default()`) gives the losses it
/// gave before the training step was made faster (recorded at commit 35e6d88, one libtorch
/// thread): the speed work changes how the loss is computed, never what it is. Three steps,
/// so the second and third also check the gradients and the optimiser's update.
#[test]
fn the_committed_configurations_step_is_unchanged() {
    tch::set_num_threads(1);
    let mut data = identity("a", [0.05, 0.02, 0.0]);
    for (name, shift) in [("up", [0.0, 0.04, 0.0]), ("left", [-0.03, 0.0, 0.02])] {
        let moved = identity(name, shift).targets.remove(0);
        data.targets.push((name.into(), moved.1, moved.2));
    }
    let set = [data];
    let config = TrainConfig::default();
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = fresh(&config, "a", dir.path()).unwrap();
    for (n, want) in RECORDED_STEPS.iter().enumerate() {
        let got = trainer.step(&set[..]).unwrap();
        let got = [got.loss, got.rgb, got.seg, got.coarse];
        println!("step {}: {got:?}", n + 1);
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() <= 1e-6, "step {}: {got:?}, recorded {want:?}", n + 1);
        }
    }
}

/// `[loss, rgb, seg, coarse]` of the first three steps, recorded at commit 35e6d88.
const RECORDED_STEPS: [[f64; 4]; 3] = [
    [0.02910522185266018, 0.006286579184234142, 0.0023054264408225813, 0.0020513215955967703],
    [0.028404245153069496, 0.005764769157394767, 0.002335870017608007, 0.0020303605124354362],
    [0.02754519321024418, 0.005503637095292409, 0.0017049667371793475, 0.0020336590241640806],
];

#[test]
fn the_forward_only_rendering_loss_ranks_registrations_by_how_far_they_got() {
    use rhpipe_geometry::rng::Rng;
    use rhpipe_reghead::loss::{rendering_loss, Registration};
    let shift = [0.08, 0.03, 0.0];
    let data = identity("a", shift);
    let (_, target, target_field) = &data.targets[0];
    let config = small();
    let moved_by = |f: f32| {
        let mut m = data.neutral.clone();
        m.positions.iter_mut().for_each(|p| *p = [p[0] + f * shift[0], p[1] + f * shift[1], p[2]]);
        m
    };
    let loss = |prediction: &Mesh| {
        let registration = Registration {
            neutral: &data.neutral,
            neutral_field: &data.neutral_field,
            prediction,
            target,
            target_field,
        };
        rendering_loss(&config, None, &registration, 4, &mut Rng::new(3, 9)).unwrap()
    };
    let [none, half, all] = [0.0, 0.5, 1.0].map(|f| loss(&moved_by(f)).total(&config));
    assert!(all < half && half < none, "{none} {half} {all}");
    // L_surface too, and it joins the total with its weight.
    let [none_surface, all_surface] = [0.0, 1.0].map(|f| loss(&moved_by(f)).surface);
    assert!(all_surface < 0.5 * none_surface, "{none_surface} {all_surface}");
    let weighted = TrainConfig { lambda_surface: 2.0, ..config.clone() };
    let moved = loss(&moved_by(0.5));
    assert!((moved.total(&weighted) - moved.total(&config) - 2.0 * moved.surface).abs() < 1e-12);
    // The same stream, the same draws: the same number.
    assert_eq!(loss(&moved_by(0.5)).total(&config), half);
    // A prediction that is not the neutral's topology is refused.
    let other = shapes::icosphere([0.0; 3], 0.3, 2);
    let registration = Registration {
        neutral: &data.neutral,
        neutral_field: &data.neutral_field,
        prediction: &other,
        target,
        target_field,
    };
    assert!(rendering_loss(&config, None, &registration, 1, &mut Rng::new(3, 9)).is_err());
}
