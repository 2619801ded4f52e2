//! The network on tch (the `torch` feature).

use crate::LpipsError;
use rhpipe_geometry::Vec3;
use std::path::Path;
use tch::nn::{self, Module};
pub use tch::Device;
use tch::{Kind, Tensor};

/// The first CUDA device, when this libtorch has CUDA and sees one.
pub fn cuda_device() -> Option<Device> {
    tch::Cuda::is_available().then_some(Device::Cuda(0))
}

/// (out, in, kernel, stride, padding) of the AlexNet convolutions.
const CONVS: [(i64, i64, i64, i64, i64); 5] =
    [(64, 3, 11, 4, 2), (192, 64, 5, 1, 2), (384, 192, 3, 1, 1), (256, 384, 3, 1, 1), (256, 256, 3, 1, 1)];
const SHIFT: [f32; 3] = [-0.030, -0.088, -0.188];
const SCALE: [f32; 3] = [0.458, 0.448, 0.450];

pub struct Lpips {
    /// Owns the parameters of the layers below.
    _vars: nn::VarStore,
    convs: Vec<nn::Conv2D>,
    lins: Vec<nn::Conv2D>,
    device: Device,
}

impl Lpips {
    /// Loads the weights onto `device` (`Device::Cpu`, or `Device::Cuda(0)` where libtorch
    /// has CUDA): the network is built with `tch::nn`, then every parameter is checked for
    /// presence and shape in the file and copied in.
    pub fn load(path: &Path, device: Device) -> Result<Lpips, LpipsError> {
        // One libtorch thread: a convolution's reductions split by the thread count, so with
        // libtorch's default (one per core) LPIPS differed in its last bit between a run that
        // had loaded `reghead` (which sets one thread) and one that had not, and between
        // machines. Evaluation parallelises over views and identities itself.
        tch::set_num_threads(1);
        let shown = path.display().to_string();
        let tensors = Tensor::read_safetensors(path)
            .map_err(|e| LpipsError::Read { path: shown.clone(), message: e.to_string() })?;
        let mut vars = nn::VarStore::new(device);
        let root = vars.root();
        let convs = CONVS
            .iter()
            .enumerate()
            .map(|(k, &(out, inp, kernel, stride, padding))| {
                nn::conv2d(
                    &root / format!("conv{}", k + 1),
                    inp,
                    out,
                    kernel,
                    nn::ConvConfig { stride, padding, ..Default::default() },
                )
            })
            .collect();
        let lins = CONVS
            .iter()
            .enumerate()
            .map(|(k, &(out, ..))| {
                nn::conv2d(&root / format!("lin{k}"), out, 1, 1, nn::ConvConfig { bias: false, ..Default::default() })
            })
            .collect();
        let mut parameters: Vec<(String, Tensor)> = vars.variables().into_iter().collect();
        parameters.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, mut var) in parameters {
            let source = tensors
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, t)| t)
                .ok_or_else(|| LpipsError::Missing { path: shown.clone(), name: name.clone() })?;
            if source.size() != var.size() {
                return Err(LpipsError::Shape {
                    path: shown.clone(),
                    name,
                    found: source.size(),
                    expected: var.size(),
                });
            }
            tch::no_grad(|| var.f_copy_(&source.to_kind(Kind::Float).to_device(device)))?;
        }
        // A fixed metric, also as a training loss: gradients go to the images only.
        vars.freeze();
        Ok(Lpips { _vars: vars, convs, lins, device })
    }

    /// An RGB image (values in [0, 1], row-major HWC) as a (1, 3, H, W) tensor.
    fn image(&self, rgb: &[Vec3], width: usize, height: usize) -> Tensor {
        let mut chw = vec![0.0f32; 3 * width * height];
        for (i, p) in rgb.iter().enumerate() {
            for c in 0..3 {
                chw[c * width * height + i] = p[c];
            }
        }
        Tensor::from_slice(&chw).reshape([1, 3, height as i64, width as i64]).to_device(self.device)
    }

    /// `2x - 1`, then the scaling layer (elementwise f32, as the per-pixel loop did).
    fn scaled(&self, x: &Tensor, legacy_01_input: bool) -> Tensor {
        let x = if legacy_01_input { x.shallow_clone() } else { x * 2.0 - 1.0 };
        let shift = Tensor::from_slice(&SHIFT).view([1, 3, 1, 1]).to_device(self.device);
        let scale = Tensor::from_slice(&SCALE).view([1, 3, 1, 1]).to_device(self.device);
        (x - shift) / scale
    }

    fn taps(&self, x: &Tensor) -> Vec<Tensor> {
        let mut taps = Vec::with_capacity(5);
        let mut h = x.shallow_clone();
        for (k, conv) in self.convs.iter().enumerate() {
            if k == 1 || k == 2 {
                h = h.max_pool2d([3, 3], [2, 2], [0, 0], [1, 1], false);
            }
            h = conv.forward(&h).relu();
            taps.push(h.shallow_clone());
        }
        taps
    }

    /// The LPIPS distance of two RGB images (values in [0, 1], row-major HWC).
    pub fn distance(
        &self,
        a: &[Vec3],
        b: &[Vec3],
        width: usize,
        height: usize,
        legacy_01_input: bool,
    ) -> Result<f64, LpipsError> {
        self.distance_between(
            &self.features(a, width, height, legacy_01_input)?,
            &self.features(b, width, height, legacy_01_input)?,
        )
    }

    /// What [`Lpips::distance`] computes of one image: its five feature maps, each of unit
    /// length per pixel. For an image compared with several others (a target view with
    /// every method's prediction), computed once: the network's forward pass is LPIPS's cost.
    pub fn features(
        &self,
        rgb: &[Vec3],
        width: usize,
        height: usize,
        legacy_01_input: bool,
    ) -> Result<Features, LpipsError> {
        tch::no_grad(|| Ok(Features(self.unit_taps(&self.image(rgb, width, height), legacy_01_input))))
    }

    /// The LPIPS distance of two images from their [`Lpips::features`]: the same value as
    /// [`Lpips::distance`] of the images.
    pub fn distance_between(&self, a: &Features, b: &Features) -> Result<f64, LpipsError> {
        tch::no_grad(|| Ok(f64::try_from(self.scored(&a.0, &b.0, 1).to_device(Device::Cpu).reshape([] as [i64; 0]))?))
    }

    /// LPIPS of two batches of RGB images (B, 3, H, W) in [0, 1], per image (B): a loss.
    /// Differentiable in the images (the training's rendered splats); the weights are frozen
    /// at load, so no gradient ever reaches them.
    pub fn f_distances(&self, a: &Tensor, b: &Tensor, legacy_01_input: bool) -> Result<Tensor, LpipsError> {
        let (batch, expected) = (a.size(), b.size());
        if batch.len() != 4 || batch[1] != 3 || batch != expected {
            return Err(LpipsError::Input { found: batch, expected });
        }
        Ok(self.scored(&self.unit_taps(a, legacy_01_input), &self.unit_taps(b, legacy_01_input), batch[0]))
    }

    /// A batch's five feature maps, each scaled to unit length over its channels per pixel.
    fn unit_taps(&self, x: &Tensor, legacy_01_input: bool) -> Vec<Tensor> {
        self.taps(&self.scaled(x, legacy_01_input)).iter().map(unit).collect()
    }

    /// Per image of a batch of `batch`: the learned layers' weighted mean squared
    /// differences of two images' unit feature maps, summed over the five taps.
    fn scored(&self, a: &[Tensor], b: &[Tensor], batch: i64) -> Tensor {
        let mut total = Tensor::zeros([batch], (Kind::Float, self.device));
        for ((fa, fb), lin) in a.iter().zip(b).zip(&self.lins) {
            let scored = lin.forward(&(fa - fb).square());
            total = total + scored.mean_dim([1i64, 2, 3].as_slice(), false, Kind::Float);
        }
        total
    }
}

/// A feature map scaled to unit length over its channels at each pixel.
fn unit(f: &Tensor) -> Tensor {
    f / (f.square().sum_dim_intlist([1i64].as_slice(), true, Kind::Float).sqrt() + 1e-10)
}

/// One image's unit feature maps ([`Lpips::features`]).
pub struct Features(Vec<Tensor>);
