//! LPIPS in a build without libtorch: the same API, and every use says so.

use crate::LpipsError;
use rhpipe_geometry::Vec3;
use std::path::Path;

/// Where LPIPS would run (a stand-in for `tch::Device`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Device {
    Cpu,
    Cuda(usize),
}

/// No CUDA without libtorch.
pub fn cuda_device() -> Option<Device> {
    None
}

/// Never constructed: [`Lpips::load`] always fails in this build.
pub struct Lpips {
    never: std::convert::Infallible,
}

impl Lpips {
    pub fn load(path: &Path, _device: Device) -> Result<Lpips, LpipsError> {
        Err(LpipsError::Unavailable { path: path.display().to_string() })
    }

    pub fn distance(
        &self,
        _a: &[Vec3],
        _b: &[Vec3],
        _width: usize,
        _height: usize,
        _legacy_01_input: bool,
    ) -> Result<f64, LpipsError> {
        match self.never {}
    }

    pub fn features(
        &self,
        _rgb: &[Vec3],
        _width: usize,
        _height: usize,
        _legacy_01_input: bool,
    ) -> Result<Features, LpipsError> {
        match self.never {}
    }

    pub fn distance_between(&self, a: &Features, _b: &Features) -> Result<f64, LpipsError> {
        match a.never {}
    }
}

/// Never constructed, like [`Lpips`].
pub struct Features {
    never: std::convert::Infallible,
}
