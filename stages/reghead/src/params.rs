//! The network's parameters by name, their deterministic initialisation, AdamW, and
//! safetensors checkpoints (written atomically: a temp file, then a rename).
//!
//! A checkpoint holds `param.<name>` for every parameter, `__meta__` (the UTF-8 JSON of
//! [`CheckpointMeta`], as a u8 tensor: what was trained, on which identities, with which
//! command), and in a training checkpoint also `adam.m.<name>` / `adam.v.<name>`, so that a
//! resumed run takes exactly the step the killed one would have taken.

use crate::RegHeadError;
use rhpipe_geometry::rng::Rng;
use std::collections::BTreeMap;
use std::path::Path;
use tch::{Device, Kind, Tensor};

pub use crate::checkpoint::{CheckpointMeta, FORMAT};

pub struct Params {
    pub tensors: BTreeMap<String, Tensor>,
}

impl Params {
    /// U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights, zeros where `zero`, ones for the
    /// layer norms' weights; from this crate's generator, in name order.
    pub fn initialised(layout: &[(String, Vec<i64>, bool)], seed: u64, device: Device) -> Params {
        let mut sorted: Vec<&(String, Vec<i64>, bool)> = layout.iter().collect();
        sorted.sort_by(|a, b| a.0.cmp(&b.0));
        let mut rng = Rng::new(seed, 0x5eed);
        let mut tensors = BTreeMap::new();
        for (name, shape, zero) in sorted {
            let count: i64 = shape.iter().product();
            let values: Vec<f32> = if *zero {
                vec![0.0; count as usize]
            } else if name.contains("norm_") {
                vec![1.0; count as usize]
            } else {
                let bound = 1.0 / (shape.last().copied().unwrap_or(1) as f32).sqrt();
                (0..count).map(|_| rng.range(-bound, bound)).collect()
            };
            let t = Tensor::from_slice(&values).view(shape.as_slice()).to_device(device).set_requires_grad(true);
            tensors.insert(name.clone(), t);
        }
        Params { tensors }
    }

    pub fn get(&self, name: &str) -> &Tensor {
        match self.tensors.get(name) {
            Some(t) => t,
            // The layout and the forward pass are written together: a missing name is a bug.
            None => panic!("RegHead parameter `{name}` is not in the layout"),
        }
    }

    pub fn device(&self) -> Device {
        self.tensors.values().next().map_or(Device::Cpu, Tensor::device)
    }

    pub fn count(&self) -> i64 {
        self.tensors.values().map(Tensor::numel).map(|n| n as i64).sum()
    }

    /// Checks names and shapes against `layout`, so a checkpoint of another architecture
    /// fails with what differs instead of a shape error deep in the forward pass.
    pub fn check(&self, layout: &[(String, Vec<i64>, bool)], path: &Path) -> Result<(), RegHeadError> {
        for (name, shape, _) in layout {
            match self.tensors.get(name) {
                None => {
                    return Err(RegHeadError::Checkpoint {
                        path: path.display().to_string(),
                        message: format!("no parameter `{name}` (another architecture?)"),
                    })
                }
                Some(t) if t.size() != *shape => {
                    return Err(RegHeadError::Checkpoint {
                        path: path.display().to_string(),
                        message: format!(
                            "parameter `{name}` has shape {:?}, the model config needs {shape:?}",
                            t.size()
                        ),
                    })
                }
                Some(_) => {}
            }
        }
        Ok(())
    }
}

/// AdamW (Loshchilov & Hutter; torch.optim.AdamW's update): decoupled weight decay.
pub struct AdamW {
    pub lr: f64,
    pub betas: (f64, f64),
    pub weight_decay: f64,
    pub eps: f64,
    pub step: usize,
    pub m: BTreeMap<String, Tensor>,
    pub v: BTreeMap<String, Tensor>,
}

impl AdamW {
    pub fn new(params: &Params, lr: f64, weight_decay: f64) -> AdamW {
        let zeros = || params.tensors.iter().map(|(n, t)| (n.clone(), t.zeros_like())).collect();
        AdamW { lr, betas: (0.9, 0.999), weight_decay, eps: 1e-8, step: 0, m: zeros(), v: zeros() }
    }

    /// One update from `gradients` (by parameter name; a parameter without one is left as
    /// it is, as torch.optim does for a parameter whose `.grad` is None).
    pub fn step(&mut self, params: &mut Params, gradients: &BTreeMap<String, Tensor>) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let (c1, c2) = (1.0 - b1.powi(self.step as i32), 1.0 - b2.powi(self.step as i32));
        tch::no_grad(|| {
            for (name, p) in params.tensors.iter_mut() {
                let Some(g) = gradients.get(name) else { continue };
                let (Some(m), Some(v)) = (self.m.get_mut(name), self.v.get_mut(name)) else { continue };
                let _ = p.g_mul_scalar_(1.0 - self.lr * self.weight_decay);
                let _ = m.g_mul_scalar_(b1);
                let _ = m.g_add_(&(g * (1.0 - b1)));
                let _ = v.g_mul_scalar_(b2);
                let _ = v.g_add_(&(g * g * (1.0 - b2)));
                let update = (&*m / c1) / ((&*v / c2).sqrt() + self.eps) * self.lr;
                let _ = p.g_sub_(&update);
            }
        });
    }
}

fn meta_tensor(meta: &CheckpointMeta) -> Tensor {
    Tensor::from_slice(serde_json::to_string(meta).unwrap_or_default().as_bytes())
}

/// Writes parameters (and the optimiser's moments, when given) atomically to `path`.
pub fn save(
    path: &Path,
    params: &Params,
    optimiser: Option<&AdamW>,
    meta: &CheckpointMeta,
) -> Result<(), RegHeadError> {
    let mut named: Vec<(String, Tensor)> = params
        .tensors
        .iter()
        .map(|(n, t)| (format!("param.{n}"), t.detach().to_device(Device::Cpu).contiguous()))
        .collect();
    if let Some(adam) = optimiser {
        named.extend(adam.m.iter().map(|(n, t)| (format!("adam.m.{n}"), t.to_device(Device::Cpu).contiguous())));
        named.extend(adam.v.iter().map(|(n, t)| (format!("adam.v.{n}"), t.to_device(Device::Cpu).contiguous())));
    }
    named.push(("__meta__".into(), meta_tensor(meta)));
    let shown = path.display().to_string();
    let io = |e: std::io::Error| RegHeadError::Checkpoint { path: shown.clone(), message: e.to_string() };
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(io)?;
    }
    let temp = path.with_extension(format!("tmp{}", std::process::id()));
    let written = Tensor::write_safetensors(&named, &temp)
        .map_err(|e| RegHeadError::Checkpoint { path: shown.clone(), message: e.to_string() });
    if written.is_err() {
        let _ = std::fs::remove_file(&temp);
        return written;
    }
    std::fs::rename(&temp, path).map_err(io)
}

/// A checkpoint read back: its parameters on `device`, its meta, and its optimiser
/// moments when it has them.
pub struct Loaded {
    pub params: Params,
    pub meta: CheckpointMeta,
    pub moments: Option<(BTreeMap<String, Tensor>, BTreeMap<String, Tensor>)>,
}

pub fn load(path: &Path, device: Device) -> Result<Loaded, RegHeadError> {
    let shown = path.display().to_string();
    let bad = |message: String| RegHeadError::Checkpoint { path: shown.clone(), message };
    if !path.is_file() {
        return Err(bad("no such file".into()));
    }
    let tensors = Tensor::read_safetensors(path).map_err(|e| bad(e.to_string()))?;
    let mut params = BTreeMap::new();
    let (mut m, mut v) = (BTreeMap::new(), BTreeMap::new());
    let mut meta = None;
    for (name, t) in tensors {
        if name == "__meta__" {
            let bytes = Vec::<u8>::try_from(&t).map_err(|e| bad(e.to_string()))?;
            meta = Some(serde_json::from_slice::<CheckpointMeta>(&bytes).map_err(|e| bad(format!("__meta__: {e}")))?);
        } else if let Some(n) = name.strip_prefix("param.") {
            params.insert(n.to_string(), t.to_kind(Kind::Float).to_device(device).set_requires_grad(true));
        } else if let Some(n) = name.strip_prefix("adam.m.") {
            m.insert(n.to_string(), t.to_kind(Kind::Float).to_device(device));
        } else if let Some(n) = name.strip_prefix("adam.v.") {
            v.insert(n.to_string(), t.to_kind(Kind::Float).to_device(device));
        }
    }
    let meta = meta.ok_or_else(|| bad("no __meta__ entry: not an rhpipe RegHead checkpoint".into()))?;
    if meta.format != FORMAT {
        return Err(bad(format!("format `{}`, this build reads `{FORMAT}`", meta.format)));
    }
    let params = Params { tensors: params };
    params.check(&crate::network::RegHead::layout(&meta.model), path)?;
    let moments =
        (!m.is_empty() && m.len() == params.tensors.len() && v.len() == params.tensors.len()).then_some((m, v));
    Ok(Loaded { params, meta, moments })
}
