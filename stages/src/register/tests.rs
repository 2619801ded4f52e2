//! register's unit tests.

/// A TRELLIS latent's channels are never read as colour unless named.
#[test]
fn the_matcher_reads_albedo_from_geometry_and_nothing_from_a_latent_by_default() {
    let mut config = RegisterConfig::default();
    assert_eq!(feature_channels_of(&config, "geometry"), Ok(vec![4, 5, 6]));
    assert_eq!(feature_channels_of(&config, "latent"), Ok(vec![]));
    config.feature_channels = Some(vec![0, 7]);
    assert_eq!(feature_channels_of(&config, "latent"), Ok(vec![0, 7]));
    config.feature_channels = Some(vec![8]);
    assert!(feature_channels_of(&config, "geometry").unwrap_err().to_string().contains("channel 8"));
}
use super::*;

#[test]
fn blending_is_linear_in_the_weights() {
    let neutral = rhpipe_geometry::shapes::icosphere([0.0; 3], 0.5, 2);
    let mut up = neutral.clone();
    up.positions.iter_mut().for_each(|p| p[1] += 0.1);
    let set =
        BlendshapeSet { identity: "x".into(), neutral: neutral.clone(), targets: vec![("up".into(), up.clone())] };
    assert_eq!(set.blend(&[]).unwrap().positions, neutral.positions);
    assert_eq!(set.blend(&[("up".into(), 1.0)]).unwrap().positions, up.positions);
    let half = set.blend(&[("up".into(), 0.5)]).unwrap();
    assert!((half.positions[0][1] - (neutral.positions[0][1] + 0.05)).abs() < 1e-6);
    assert!(set.blend(&[("down".into(), 1.0)]).unwrap_err().to_string().contains("no blendshape `down`"));
}
