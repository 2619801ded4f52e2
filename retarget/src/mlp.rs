//! g_ψ at inference: a small ReLU MLP from the 51 shared ARKit coefficients to the
//! vocabulary's weights, in plain Rust (no libtorch: ~10 k multiply-adds a frame, far below
//! a libtorch call's overhead, and the no-`torch` build retargets too). The file is JSON:
//! the weights as written by `rhpipe retarget-train` (f32, shortest round-trip decimals) with
//! the command, seed and losses that made them.

use crate::arkit::{Coefficients, RIG_COEFFICIENTS};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "rhpipe-retarget-mlp-v1";

/// The committed g_ψ (for the RegHead release's vocabulary).
pub fn bundled_model_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/g_psi.json")
}

#[derive(Debug, thiserror::Error)]
#[error("model {}: {message}", path.display())]
pub struct ModelError {
    pub path: PathBuf,
    pub message: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Layer {
    /// `out × in`, row-major.
    pub weight: Vec<Vec<f32>>,
    pub bias: Vec<f32>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MlpFile {
    pub format: String,
    /// ARKit names, the input order.
    pub inputs: Vec<String>,
    /// Vocabulary targets, the output order.
    pub outputs: Vec<String>,
    /// ReLU after every layer but the last.
    pub layers: Vec<Layer>,
    /// How it was made: command, seed, steps, losses (not read).
    pub training: serde_json::Value,
}

pub struct Mlp {
    pub outputs: Vec<String>,
    /// (weight out×in row-major, bias, in, out).
    layers: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
}

/// The widest layer g_ψ may have (inference keeps two layers' activations on the stack).
pub const MAX_WIDTH: usize = 256;

impl Mlp {
    pub fn from_file(file: &MlpFile) -> Result<Mlp, String> {
        if file.format != FORMAT {
            return Err(format!("format `{}`, expected `{FORMAT}`", file.format));
        }
        let expected: Vec<&str> = crate::arkit::NAMES[..RIG_COEFFICIENTS].to_vec();
        if file.inputs != expected {
            return Err("its inputs are not ARKit's 51 shared coefficients in rhpipe's order".to_string());
        }
        let mut width = RIG_COEFFICIENTS;
        let mut layers = Vec::new();
        for (l, layer) in file.layers.iter().enumerate() {
            let out = layer.bias.len();
            if out > MAX_WIDTH {
                return Err(format!("layer {l} is {out} wide, more than {MAX_WIDTH}"));
            }
            if layer.weight.len() != out || layer.weight.iter().any(|row| row.len() != width) {
                return Err(format!("layer {l}: expected a {out} × {width} weight"));
            }
            let flat: Vec<f32> = layer.weight.iter().flatten().copied().collect();
            if flat.iter().chain(&layer.bias).any(|v| !v.is_finite()) {
                return Err(format!("layer {l} has a non-finite parameter"));
            }
            layers.push((flat, layer.bias.clone(), width, out));
            width = out;
        }
        if width != file.outputs.len() || layers.is_empty() {
            return Err(format!("{width} outputs for {} target names", file.outputs.len()));
        }
        Ok(Mlp { outputs: file.outputs.clone(), layers })
    }

    pub fn load(path: &Path, targets: &[String]) -> Result<Mlp, ModelError> {
        let error = |message: String| ModelError { path: path.to_path_buf(), message };
        let text = std::fs::read_to_string(path).map_err(|e| error(e.to_string()))?;
        let file: MlpFile = serde_json::from_str(&text).map_err(|e| error(e.to_string()))?;
        let mlp = Mlp::from_file(&file).map_err(error)?;
        if mlp.outputs != targets {
            return Err(error(format!(
                "it was trained for the targets {:?}, the vocabulary's are {targets:?} (train one: rhpipe retarget-train)",
                mlp.outputs
            )));
        }
        Ok(mlp)
    }

    /// The vocabulary weights of coefficients `c` into `out` (no allocation: layers are at
    /// most [`MAX_WIDTH`] wide).
    pub fn weights_into(&self, c: &Coefficients, out: &mut [f32]) {
        let mut a = [0.0f32; MAX_WIDTH];
        let mut b = [0.0f32; MAX_WIDTH];
        let (mut input, mut output) = (&mut a, &mut b);
        input[..RIG_COEFFICIENTS].copy_from_slice(&c[..RIG_COEFFICIENTS]);
        let last = self.layers.len() - 1;
        for (l, (weight, bias, n_in, n_out)) in self.layers.iter().enumerate() {
            for o in 0..*n_out {
                let row = &weight[o * n_in..(o + 1) * n_in];
                let z = bias[o] + row.iter().zip(&input[..*n_in]).map(|(w, x)| w * x).sum::<f32>();
                output[o] = if l < last { z.max(0.0) } else { z };
            }
            std::mem::swap(&mut input, &mut output);
        }
        out.copy_from_slice(&input[..out.len()]);
    }
}
