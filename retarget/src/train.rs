//! g_ψ's offline training on tch (libtorch): the mapping as the teacher in the tracker's
//! coefficient space, plus the geometric consistency term on the human rig (`rig.rs`),
//!
//! `L = mean_b |g(w_b) − m(w_b)|² / T + λ · mean_b r_bᵀ G r_b`, `r_b = w_b − e_n − E g(w_b)`,
//!
//! `m` the mapping, `E` the exemplars' offsets from the neutral's, `G` the rig's Gram matrix
//! (cm², ICT's units). The teacher alone cannot represent what the vocabulary cannot show
//! (it clamps a jaw past the neutral's, ignores a one-sided smile's asymmetry); the
//! consistency term pulls the weights towards the vocabulary combination that looks most
//! like the human face, and the teacher keeps them semantic where the rig is ambiguous.
//! Deterministic for a seed: one thread, parameters initialised from rhpipe's own generator.

use crate::arkit::{Coefficients, NAMES, RIG_COEFFICIENTS};
use crate::mapping::Mapping;
use crate::mlp::{Layer, MlpFile, FORMAT};
use crate::rig::Gram;
use rhpipe_geometry::rng::Rng;
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainConfig {
    pub seed: u64,
    pub steps: usize,
    pub batch: usize,
    /// Width of the two hidden layers.
    pub hidden: usize,
    pub learning_rate: f64,
    /// λ, the weight of the geometric consistency term (per cm²).
    pub consistency_weight: f64,
    /// Sampled coefficient vectors (`samples.rs`), besides the takes' frames.
    pub sampled: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            seed: 7,
            steps: 4000,
            batch: 256,
            hidden: 64,
            learning_rate: 2e-3,
            consistency_weight: 1.0,
            sampled: 20_000,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("nothing to train on")]
    NoData,
}

/// The MLP on `x`: ReLU after every layer but the last (what `mlp.rs` computes in Rust).
fn forward(layers: &[(Tensor, Tensor)], x: &Tensor) -> Tensor {
    let mut a = x.shallow_clone();
    for (l, (w, b)) in layers.iter().enumerate() {
        a = a.matmul(&w.tr()) + b;
        if l + 1 < layers.len() {
            a = a.relu();
        }
    }
    a
}

fn matrix(rows: &[Vec<f32>], cols: usize) -> Tensor {
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    Tensor::from_slice(&flat).reshape([rows.len() as i64, cols as i64])
}

/// Trains g_ψ on `vectors` (sampled and tracked coefficient vectors); the weights as the file
/// `mlp.rs` reads, `training` left for the caller to describe.
pub fn train(
    mapping: &Mapping,
    gram: &Gram,
    vectors: &[Coefficients],
    config: &TrainConfig,
) -> Result<MlpFile, TrainError> {
    if vectors.is_empty() {
        return Err(TrainError::NoData);
    }
    tch::set_num_threads(1);
    let (n, t, h) = (RIG_COEFFICIENTS, mapping.targets.len(), config.hidden);
    let inputs = matrix(&vectors.iter().map(|c| c[..n].to_vec()).collect::<Vec<_>>(), n);
    let teacher = matrix(&vectors.iter().map(|c| mapping.weights(c)).collect::<Vec<_>>(), t);
    let neutral = Tensor::from_slice(&mapping.neutral_exemplar[..n]);
    let offsets = matrix(
        &mapping
            .target_exemplars
            .iter()
            .map(|e| (0..n).map(|i| e[i] - mapping.neutral_exemplar[i]).collect())
            .collect::<Vec<_>>(),
        n,
    );
    let g = Tensor::from_slice(&gram.0.iter().map(|&v| v as f32).collect::<Vec<_>>()).reshape([n as i64, n as i64]);
    let mut rng = Rng::new(config.seed, 0x6753_6931);
    let vs = nn::VarStore::new(Device::Cpu);
    let widths = [(n, h), (h, h), (h, t)];
    let layers: Vec<(Tensor, Tensor)> = widths
        .iter()
        .enumerate()
        .map(|(l, &(i, o))| {
            // torch.nn.Linear's default: U(−1/√in, 1/√in) for weight and bias.
            let bound = 1.0 / (i as f32).sqrt();
            let w: Vec<f32> = (0..i * o).map(|_| rng.range(-bound, bound)).collect();
            let b: Vec<f32> = (0..o).map(|_| rng.range(-bound, bound)).collect();
            let root = vs.root();
            let weight = root.var_copy(&format!("w{l}"), &Tensor::from_slice(&w).reshape([o as i64, i as i64]));
            let bias = root.var_copy(&format!("b{l}"), &Tensor::from_slice(&b));
            (weight, bias)
        })
        .collect();
    let mut optimizer = nn::Adam::default().build(&vs, config.learning_rate)?;
    let count = vectors.len();
    for step in 0..config.steps {
        let picks: Vec<i64> = (0..config.batch).map(|_| rng.below(count) as i64).collect();
        let index = Tensor::from_slice(&picks);
        let (x, y) = (inputs.index_select(0, &index), teacher.index_select(0, &index));
        let out = forward(&layers, &x);
        let supervision = (&out - &y).square().mean(Kind::Float);
        let residual = &x - &neutral - out.matmul(&offsets);
        let consistency = (residual.matmul(&g) * &residual).sum_dim_intlist(1, false, Kind::Float).mean(Kind::Float);
        let loss = &supervision + consistency * config.consistency_weight;
        optimizer.backward_step(&loss);
        if step % 500 == 0 || step + 1 == config.steps {
            tracing::info!(
                "g_psi step {step}: loss {:.5} (supervision {:.5})",
                loss.double_value(&[]),
                supervision.double_value(&[])
            );
        }
    }
    let layers = layers
        .iter()
        .map(|(w, b)| -> Result<Layer, TrainError> {
            let rows = w.size()[0] as usize;
            let flat = Vec::<f32>::try_from(w.flatten(0, -1))?;
            let cols = flat.len() / rows;
            Ok(Layer { weight: flat.chunks(cols).map(<[f32]>::to_vec).collect(), bias: Vec::<f32>::try_from(b)? })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(MlpFile {
        format: FORMAT.to_string(),
        inputs: NAMES[..n].iter().map(|s| s.to_string()).collect(),
        outputs: mapping.targets.clone(),
        layers,
        training: serde_json::Value::Null,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mlp::Mlp;

    /// The RegHead release's expressions and neutral (`rhpipe_stages::release::vocabulary`).
    fn vocabulary() -> (Vec<String>, String) {
        let v = rhpipe_stages::release::vocabulary();
        (v.expressions, v.neutral)
    }

    /// A rig-free Gram (identity: every coefficient moves its own vertex by 1): enough to
    /// check the optimisation, not its values.
    fn unit_gram() -> Gram {
        let n = RIG_COEFFICIENTS;
        Gram((0..n * n).map(|k| if k / n == k % n { 1.0 / n as f64 } else { 0.0 }).collect())
    }

    #[test]
    fn training_is_deterministic_and_the_rust_forward_is_libtorch_s() {
        let (e, n) = vocabulary();
        let mapping = Mapping::default_for(&e, &n).unwrap();
        let vectors = crate::samples::samples(3, 0, 500);
        let config = TrainConfig { steps: 60, batch: 32, hidden: 16, sampled: 500, ..TrainConfig::default() };
        let a = train(&mapping, &unit_gram(), &vectors, &config).unwrap();
        let b = train(&mapping, &unit_gram(), &vectors, &config).unwrap();
        assert_eq!(serde_json::to_string(&a).unwrap(), serde_json::to_string(&b).unwrap());
        let layers: Vec<(Tensor, Tensor)> =
            a.layers.iter().map(|l| (matrix(&l.weight, l.weight[0].len()), Tensor::from_slice(&l.bias))).collect();
        let x =
            matrix(&vectors[..50].iter().map(|c| c[..RIG_COEFFICIENTS].to_vec()).collect::<Vec<_>>(), RIG_COEFFICIENTS);
        let torch = Vec::<f32>::try_from(forward(&layers, &x).flatten(0, -1)).unwrap();
        let mlp = Mlp::from_file(&a).unwrap();
        let t = mapping.targets.len();
        let mut out = vec![0.0f32; t];
        for (i, c) in vectors[..50].iter().enumerate() {
            mlp.weights_into(c, &mut out);
            for k in 0..t {
                assert!(
                    (out[k] - torch[i * t + k]).abs() < 1e-6,
                    "vector {i} target {k}: {} vs {}",
                    out[k],
                    torch[i * t + k]
                );
            }
        }
    }
}
