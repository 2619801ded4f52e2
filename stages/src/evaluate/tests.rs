//! evaluate's unit tests.

use super::*;

#[test]
fn amplitude_slots_name_their_columns() {
    let names = ["target_depth", "pred_depth", "target_rgb", "pred_rgb"];
    for (r, (region, _)) in crate::segment::REGIONS.iter().enumerate() {
        for (a, name) in Amplitude::ALL.into_iter().zip(names) {
            assert_eq!(AMPLITUDE_COLUMNS[a.slot(r)], format!("{region}_{name}"));
        }
    }
    assert_eq!(AMPLITUDE_COLUMNS.len(), crate::segment::REGIONS.len() * Amplitude::ALL.len());
    assert_eq!(METRIC_COLUMNS[LPIPS], "lpips");
}
use rhpipe_geometry::shapes;

fn front(size: u32) -> Camera {
    Camera::front(size)
}

#[test]
fn a_mesh_against_itself_is_perfect() {
    let device = Device::new("verbose=0").unwrap();
    let mut mesh = shapes::icosphere([0.0; 3], 0.4, 3);
    mesh.colors = Some(mesh.positions.iter().map(|p| [0.5 + p[0], 0.5, 0.5 - p[1]]).collect());
    let cameras = ViewSet::Evaluation.cameras(96, 96);
    let frames = render_all(&device, &mesh, &cameras).unwrap();
    for (f, camera) in frames.iter().zip(&cameras) {
        let m = view_metrics(f, f, camera, &EvaluateConfig::default(), None).unwrap();
        assert_eq!(m[0], Some(rhpipe_metrics::PSNR_CEILING_DB), "PSNR: identical renders at the ceiling, not inf");
        assert!((m[1].unwrap() - 1.0).abs() < 1e-12, "SSIM");
        assert_eq!(m[2], None, "LPIPS is missing, not a number");
        assert_eq!(m[3], Some(0.0), "Chamfer");
        assert_eq!(m[4], Some(0.0), "depth error");
        assert!((m[5].unwrap() - 1.0).abs() < 1e-6, "normal consistency");
        assert_eq!(m[6], Some(1.0), "IoU");
    }
}

#[test]
#[cfg(feature = "torch")]
fn lpips_of_a_render_against_itself_is_zero_and_of_another_positive() {
    let weights =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/golden/lpips_alex_rand_seed0.safetensors");
    let config = EvaluateConfig { lpips_weights: Some(weights), ..EvaluateConfig::default() };
    let model = load_lpips(&config).unwrap().expect("weights configured");
    let device = Device::new("verbose=0").unwrap();
    let mut a = shapes::icosphere([0.0; 3], 0.4, 3);
    a.colors = Some(a.positions.iter().map(|p| [0.5 + p[0], 0.5, 0.5 - p[1]]).collect());
    let mut b = a.clone();
    b.positions.iter_mut().for_each(|p| p[0] += 0.05);
    let camera = [front(64)];
    let (fa, fb) = (render_all(&device, &a, &camera).unwrap(), render_all(&device, &b, &camera).unwrap());
    assert_eq!(view_metrics(&fa[0], &fa[0], &camera[0], &config, Some(&model)).unwrap()[2], Some(0.0));
    assert!(view_metrics(&fb[0], &fa[0], &camera[0], &config, Some(&model)).unwrap()[2].unwrap() > 0.0);
    let cuda = EvaluateConfig { device: LpipsDevice::Cuda, ..config };
    if rhpipe_lpips::cuda_device().is_none() {
        assert!(load_lpips(&cuda).err().unwrap().to_string().contains("no CUDA device"));
    }
}

/// A prediction that is the target neutral (every prediction of `identity`) or its own
/// target is not rendered again: it is scored on the renders of that same mesh.
#[test]
fn a_mesh_rendered_for_the_identity_is_rendered_once() {
    let device = Device::new("verbose=0").unwrap();
    let neutral = shapes::icosphere([0.0; 3], 0.4, 3);
    let (smile, other) =
        (neutral.transformed(&Similarity { scale: 1.1, ..Similarity::IDENTITY }), shapes::icosphere([0.0; 3], 0.3, 2));
    let cameras = ViewSet::Evaluation.cameras(32, 32);
    let mut renders = Renders::new(&device, &cameras, front(16), &neutral);
    let target = renders.target(&smile).unwrap();
    assert_eq!(target, Slot::Target);
    assert_eq!(renders.prediction(&smile, &smile, target).unwrap(), Slot::Target);
    assert_eq!(renders.prediction(&neutral, &smile, target).unwrap(), Slot::Neutral);
    assert_eq!(renders.prediction(&other, &smile, target).unwrap(), Slot::Prediction);
    assert_eq!(renders.target(&neutral).unwrap(), Slot::Neutral);
    // Each slot holds its mesh's renders (views and thumbnail).
    for (slot, mesh) in [(Slot::Target, &smile), (Slot::Neutral, &neutral), (Slot::Prediction, &other)] {
        let fresh = render_all(&device, mesh, &cameras).unwrap();
        assert!(
            renders.views(slot).iter().zip(&fresh).all(|(a, b)| a.hit == b.hit && a.depth == b.depth && a.rgb == b.rgb),
            "{slot:?}"
        );
        assert_eq!(renders.thumbnail(slot), png(&render_all(&device, mesh, &[front(16)]).unwrap()[0]), "{slot:?}");
    }
}

/// Every pixel of every region mask is a candidate, and the candidates are fewer than
/// the hits (what the reference keeps per method shrinks).
#[test]
fn region_candidates_contain_every_region_pixel() {
    let device = Device::new("verbose=0").unwrap();
    let mesh = shapes::icosphere([0.0; 3], 0.4, 4);
    let mut voxels: Vec<u32> =
        rhpipe_geometry::voxel::voxelize(&mesh.positions, &mesh.triangles).into_iter().map(|(v, _)| v).collect();
    voxels.dedup();
    // Channel 0 on one side, channel 1 a band below, with values near the threshold.
    let seg: Vec<f32> = voxels
        .iter()
        .flat_map(|&v| {
            let c = rhpipe_geometry::voxel::centre(v);
            [if c[0] > 0.15 { 1.0 } else { 0.0 }, if c[1] < -0.2 { 0.55 } else { 0.3 }]
        })
        .collect();
    let field = VoxelField::new(&voxels, seg, 2);
    let cameras = ViewSet::Evaluation.cameras(96, 96);
    let candidates = region_candidates(std::iter::once(&field), &cameras);
    let (mut in_regions, mut hits, mut kept) = (0, 0, 0);
    for ((frame, camera), can) in render_all(&device, &mesh, &cameras).unwrap().iter().zip(&cameras).zip(&candidates) {
        for region in region_masks(frame, Some(&field)) {
            assert!(region.iter().zip(can).all(|(r, c)| !r || *c), "{}", camera.name);
            in_regions += region.iter().filter(|r| **r).count();
        }
        hits += frame.hit.iter().filter(|h| **h).count();
        kept += frame.hit.iter().zip(can).filter(|(h, c)| **h && **c).count();
    }
    assert!(in_regions > 1000 && kept < hits * 3 / 4, "{in_regions} region pixels, {kept} of {hits} hits kept");
}

#[test]
fn a_known_shift_gives_the_known_depth_error() {
    let device = Device::new("verbose=0").unwrap();
    // A plane facing the front camera, moved 0.03 towards it: every pixel hit in both
    // is 0.03 nearer; the plane is larger than the view, so the silhouettes agree.
    let (a, b) = (shapes::quad(-2.0, 2.0, -2.0, 2.0, 0.0), shapes::quad(-2.0, 2.0, -2.0, 2.0, 0.03));
    let camera = [front(64)];
    let (fa, fb) = (render_all(&device, &a, &camera).unwrap(), render_all(&device, &b, &camera).unwrap());
    let m = view_metrics(&fb[0], &fa[0], &camera[0], &EvaluateConfig::default(), None).unwrap();
    assert!((m[4].unwrap() - 0.03).abs() < 1e-5, "{:?}", m[4]);
    assert_eq!(m[6], Some(1.0));
    assert!((m[5].unwrap() - 1.0).abs() < 1e-6);
}

#[test]
fn imported_predictions_are_brought_onto_the_target_neutral() {
    let device = Device::new("verbose=0").unwrap();
    let target = shapes::icosphere([0.0; 3], 0.45, 3);
    let (s, c) = 0.2f64.sin_cos();
    let frame = Similarity {
        scale: 2.0,
        rotation: [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
        translation: [0.3, -0.1, 0.2],
    };
    let predicted = target.transformed(&frame);
    // Corresponded: Procrustes on the shared vertices recovers the inverse exactly.
    let fit = neutral_alignment(&device, "imported", &predicted, true, &target).unwrap();
    for (p, q) in predicted.positions.iter().zip(&target.positions) {
        let back = fit.apply(*p);
        assert!((0..3).all(|k| (back[k] - q[k]).abs() < 1e-4));
    }
    // Another topology: the ICP fit puts it on the target surface.
    let other = shapes::icosphere([0.0; 3], 0.45, 4);
    let moved = other.transformed(&Similarity { scale: 1.5, ..Similarity::IDENTITY });
    let fit = neutral_alignment(&device, "imported", &moved, false, &target).unwrap();
    assert!((fit.scale - 1.0 / 1.5).abs() < 0.01, "{}", fit.scale);
    assert_eq!(neutral_alignment(&device, "optim", &predicted, true, &target).unwrap(), Similarity::IDENTITY);
    // `reghead` keeps the aligned target neutral as its neutral and goes through the
    // Procrustes fit (docs/stages.md): the fit is the identity to rounding.
    let fit = neutral_alignment(&device, "reghead", &target, true, &target).unwrap();
    let identity = Similarity::IDENTITY;
    assert!((fit.scale - 1.0).abs() < 1e-9, "{fit:?}");
    assert!((0..3).all(|i| fit.translation[i].abs() < 1e-9), "{fit:?}");
    assert!((0..3).all(|i| (0..3).all(|j| (fit.rotation[i][j] - identity.rotation[i][j]).abs() < 1e-9)), "{fit:?}");
}
