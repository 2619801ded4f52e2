//! The `reghead` registration method's entry point: trained weights loaded once (as plain
//! data, shared by every thread), a network built from them per identity (libtorch tensors
//! are not shared across threads), then per target the per-anchor transforms. Built
//! without `torch`, loading says so.

use crate::neighbourhood::TokenField;
use crate::RegHeadError;
use rhpipe_geometry::rng::Rng;
use rhpipe_geometry::Vec3;
use rhpipe_motion::PivotedSimilarity;
use std::path::Path;

pub struct Registrar {
    /// (name, shape, values) of every parameter.
    #[cfg(feature = "torch")]
    weights: Vec<(String, Vec<i64>, Vec<f32>)>,
    #[cfg(feature = "torch")]
    device: tch::Device,
    /// Without the network there is nothing to load, so no `Registrar` can exist.
    #[cfg(not(feature = "torch"))]
    never: std::convert::Infallible,
    pub meta: crate::CheckpointMeta,
}

/// One network, built from the loaded weights for one thread's work (a target).
pub struct Session {
    #[cfg(feature = "torch")]
    model: crate::network::RegHead,
    #[cfg(not(feature = "torch"))]
    never: std::convert::Infallible,
}

impl Registrar {
    /// Loads `weights` for `device` (`cpu` / `cuda`).
    #[cfg(feature = "torch")]
    pub fn load(weights: &Path, device: &str) -> Result<Registrar, RegHeadError> {
        let device = crate::training::device(device)?;
        // One libtorch thread: `register` already runs identities in parallel (rayon), and
        // libtorch's idle OpenMP workers spin-wait on the cores the other identities' work
        // (`optim`) needs — with its default threads `optim` ran 6x slower beside it.
        tch::set_num_threads(1);
        let loaded = crate::params::load(weights, tch::Device::Cpu)?;
        let weights =
            loaded.params.tensors.iter().map(|(n, t)| (n.clone(), t.size(), crate::network::to_vec(t))).collect();
        Ok(Registrar { weights, device, meta: loaded.meta })
    }

    #[cfg(not(feature = "torch"))]
    pub fn load(_weights: &Path, _device: &str) -> Result<Registrar, RegHeadError> {
        Err(RegHeadError::Unavailable(crate::UNAVAILABLE))
    }

    /// Whether the network was trained on the fixed anchor layout (the ablation): `register`
    /// then uses that layout too.
    pub fn training_fixed_anchors(&self) -> bool {
        self.meta.training.get("fixed_anchors").and_then(serde_json::Value::as_bool).unwrap_or(false)
    }

    /// Whether the network's tokens carry the segmentation channels.
    pub fn segmentation(&self) -> bool {
        self.meta.model.segmentation
    }

    /// The anchor graph of a neutral's anchors (once per identity).
    #[cfg_attr(not(feature = "torch"), allow(unused_variables))]
    pub fn graph(&self, anchors: &[Vec3]) -> Vec<u32> {
        #[cfg(feature = "torch")]
        return crate::network::anchor_graph(anchors, self.meta.model.graph_neighbours);
        #[cfg(not(feature = "torch"))]
        match self.never {}
    }

    #[cfg(feature = "torch")]
    pub fn session(&self) -> Session {
        let tensors = self
            .weights
            .iter()
            .map(|(n, shape, values)| (n.clone(), crate::network::tensor(values, shape, self.device)))
            .collect();
        Session {
            model: crate::network::RegHead::from_params(self.meta.model.clone(), crate::params::Params { tensors }),
        }
    }

    #[cfg(not(feature = "torch"))]
    pub fn session(&self) -> Session {
        match self.never {}
    }
}

impl Session {
    /// The transforms registering the neutral (its `anchors`, `graph`, token field) to one
    /// target; global tokens drawn from `rng`.
    #[cfg_attr(not(feature = "torch"), allow(unused_variables))]
    pub fn register(
        &self,
        anchors: &[Vec3],
        graph: &[u32],
        neutral: &TokenField,
        target: &TokenField,
        rng: &mut Rng,
    ) -> Vec<PivotedSimilarity> {
        #[cfg(feature = "torch")]
        return crate::training::infer(
            &self.model,
            &crate::network::NeutralSide { anchors, field: neutral },
            graph,
            target,
            rng,
        );
        #[cfg(not(feature = "torch"))]
        match self.never {}
    }
}
