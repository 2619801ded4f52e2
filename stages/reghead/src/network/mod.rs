//! The network (paper Sec. 3.3, "Feed-Forward Registration"), on libtorch:
//!
//! > "For each anchor a_k, we form a neutral anchor token h_k^0 by encoding its position
//! > together with the interpolated neutral voxel tokens. [...] global tokens v^t by
//! > randomly subsampling the valid voxels from the target feature field [...] encoding
//! > each voxel's position and feature." — `anchor_tokens`, `global_tokens`.
//! > "h_k^{t,global} = XAttn(h_k^0, v^t). From h^{t,global} we predict a coarse anchor
//! > transform T_k^{t,0} and warp the anchors" — `global_stage`.
//! > "we gather a structured stencil neighborhood around each coarsely warped anchor [...]
//! > encode each neighbor voxel into a token using its relative offset and voxel tokens"
//! > (appendix: "together with voxel features and feature differences to the neutral
//! > field") "h^{t,loc} = LocalXAttn(h^{t,global}, {n_km}), followed by lightweight
//! > anchor-graph self-attention [...] predict a residual transform and compose it with the
//! > coarse transform: T_k^t = dT_k^t ∘ T_k^{t,0}" — `local_stage`.
//!
//! Choices the paper leaves open, and why:
//! - **Transform parameters** (7 per anchor): log-scale `0.2 tanh(p0)` (scale within
//!   0.82-1.22: expressions do not grow the face), a rotation from the quaternion
//!   `(1, p1, p2, p3)` normalised (identity at zero, no singularity near it, unlike axis-
//!   angle's derivative at 0), and a translation `0.05 p4..6` plus a *soft-argmax* term: a
//!   learned gate (0 at start) times the attention-weighted mean of the attended tokens'
//!   positions minus the anchor. Why the soft-argmax: matching is what the attention
//!   does; reading its weights as a displacement gives the heads a direct path from "this
//!   token looks like me" to "move there", which a small network on 2 CPU cores otherwise
//!   learns slowly. The heads' last layers and the gates start at zero, so an untrained
//!   network is the identity registration.
//! - **Encodings**: positions by Fourier features `x, sin/cos(2^l pi x)` (l < `frequencies`;
//!   the head spans [-0.5, 0.5]); stencil offsets in voxel units / 3 with 3 octaves.
//! - **Blocks**: pre-norm residual attention (`heads` heads) + a 2x-wide GELU feed-forward,
//!   one block per stage; width 32, 2 heads by default (the CPU configuration).
//! - Parameters are initialised from the config's seed by this crate's own generator
//!   (U(-1/sqrt(in), 1/sqrt(in)), as `torch.nn.Linear`), so a seed means the same network
//!   on any device.

use crate::config::{ModelConfig, TOKEN_CHANNELS};
use crate::neighbourhood::{stencil_offsets, TokenField, SLOTS};
use crate::params::Params;
use rayon::prelude::*;
use rhpipe_geometry::voxel;
use rhpipe_geometry::Vec3;
use tch::{Device, Kind, Tensor};

mod transforms;
use transforms::rotation_matrices;
pub use transforms::{tensor, to_vec, Transforms};

fn flat(points: &[Vec3]) -> Vec<f32> {
    points.iter().flatten().copied().collect()
}

/// The neutral side of one identity, shared by every target.
pub struct NeutralSide<'a> {
    pub anchors: &'a [Vec3],
    pub field: &'a TokenField,
}

/// What the network predicts for one target.
pub struct Prediction {
    pub coarse: Transforms,
    pub transforms: Transforms,
    /// The coarsely warped anchors `a + t0` (K, 3): L_coarse's points.
    pub coarse_anchors: Tensor,
}

pub struct RegHead {
    pub params: Params,
    pub config: ModelConfig,
    pub device: Device,
    offsets: Vec<[i32; 3]>,
}

/// What a query attends over.
enum Tokens<'a> {
    /// (M, d), the same for every query (the global tokens).
    Shared(&'a Tensor),
    /// (B, M, d), each query its own.
    Own(&'a Tensor),
    /// Each query its own tokens `layer(hidden)` (`hidden` (B, M, ·), `layer` a linear's
    /// name), never computed: the layer is folded into the attention.
    Projected { hidden: &'a Tensor, layer: &'a str },
}

/// Anchors per pass through the local matcher's slot tokens (see `local_stage`).
const LOCAL_CHUNK: i64 = 128;

/// The per-stage weights' names (see `RegHead::layout`).
const BLOCKS: [&str; 3] = ["global", "local", "graph"];

impl RegHead {
    /// The layout of every parameter: (name, shape, zero-initialised).
    pub fn layout(config: &ModelConfig) -> Vec<(String, Vec<i64>, bool)> {
        let d = config.width as i64;
        let pe = 3 + 6 * config.frequencies as i64;
        let c = TOKEN_CHANNELS as i64;
        let mut out = Vec::new();
        let mut linear = |name: &str, inputs: i64, outputs: i64, zero: bool| {
            out.push((format!("{name}.weight"), vec![outputs, inputs], zero));
            out.push((format!("{name}.bias"), vec![outputs], true));
        };
        linear("anchor.0", pe + c, d, false);
        linear("anchor.1", d, d, false);
        linear("global_token.0", pe + c, d, false);
        linear("global_token.1", d, d, false);
        linear("local_token.0", 3 + 6 * 3 + 2 * c, d, false);
        linear("local_token.1", d, d, false);
        linear("graph_position", pe, d, false);
        for block in BLOCKS {
            for p in ["q", "k", "v", "o"] {
                linear(&format!("{block}.attention.{p}"), d, d, false);
            }
            linear(&format!("{block}.ffn.0"), d, 2 * d, false);
            linear(&format!("{block}.ffn.1"), 2 * d, d, false);
        }
        for head in ["coarse_head", "fine_head"] {
            linear(&format!("{head}.0"), d, d, false);
            linear(&format!("{head}.1"), d, 7, true);
        }
        for block in BLOCKS {
            for norm in ["norm_query", "norm_ffn"] {
                out.push((format!("{block}.{norm}.weight"), vec![d], false));
                out.push((format!("{block}.{norm}.bias"), vec![d], true));
            }
        }
        out.push(("coarse_gate".into(), vec![1], true));
        out.push(("fine_gate".into(), vec![1], true));
        out
    }

    /// A fresh network from `seed`.
    pub fn new(config: ModelConfig, seed: u64, device: Device) -> RegHead {
        RegHead {
            params: Params::initialised(&Self::layout(&config), seed, device),
            config,
            device,
            offsets: stencil_offsets(),
        }
    }

    /// A network around loaded parameters (checked against the layout by the caller).
    pub fn from_params(config: ModelConfig, params: Params) -> RegHead {
        let device = params.device();
        RegHead { params, config, device, offsets: stencil_offsets() }
    }

    fn p(&self, name: &str) -> &Tensor {
        self.params.get(name)
    }

    fn linear(&self, name: &str, x: &Tensor) -> Tensor {
        x.linear(self.p(&format!("{name}.weight")), Some(self.p(&format!("{name}.bias"))))
    }

    fn mlp(&self, name: &str, x: &Tensor) -> Tensor {
        self.mlp_after(name, self.linear(&format!("{name}.0"), x))
    }

    /// The MLP `name` from its first layer's output.
    fn mlp_after(&self, name: &str, first: Tensor) -> Tensor {
        self.linear(&format!("{name}.1"), &first.gelu("none"))
    }

    fn norm(&self, name: &str, x: &Tensor) -> Tensor {
        x.layer_norm(
            [self.config.width as i64],
            Some(self.p(&format!("{name}.weight"))),
            Some(self.p(&format!("{name}.bias"))),
            1e-5,
            false,
        )
    }

    /// The linear layer `name` of `[x, sin(2^0 pi x), cos(2^0 pi x), ..., cos(2^(L-1) pi x),
    /// rest]` (the Fourier encoding of `x` (.., 3), L = `octaves`, then the rest's channels),
    /// without building that concatenation: each part's product with its weight columns is
    /// accumulated in place into `rest` — what the rest's channels give, bias included
    /// (`rest_linear`) — or into the bias alone (the local matcher encodes 180,000 offsets per
    /// target, and concatenating narrow channels, or adding the parts, costs more than the
    /// products).
    fn encoded_linear(&self, name: &str, x: &Tensor, octaves: usize, rest: Option<Tensor>) -> Tensor {
        let weight = self.p(&format!("{name}.weight"));
        let (octaves, width) = (octaves as i64, weight.size()[0]);
        let mut shape = x.size();
        *shape.last_mut().expect("points have coordinates") = width;
        let x = x.reshape([-1, 3]);
        let scales: Vec<f32> = (0..octaves).map(|l| (std::f64::consts::PI * (1u64 << l) as f64) as f32).collect();
        let scaled = (x.unsqueeze(1) * tensor(&scales, &[octaves, 1], self.device)).flatten(1, 2); // (n, L x 3), octave-major
                                                                                                   // Octave l's sines are the encoding's channels 3 + 6l + (0..3), its cosines the 3 after.
        let columns = |phase: i64| {
            weight
                .index_select(
                    1,
                    &Tensor::from_slice(
                        &(0..octaves)
                            .flat_map(|l| (0..3).map(move |j| 3 + 6 * l + 3 * phase + j))
                            .collect::<Vec<i64>>(),
                    )
                    .to_device(self.device),
                )
                .tr()
        };
        let out = match rest {
            Some(rest) => rest.reshape([-1, width]).addmm(&x, &weight.narrow(1, 0, 3).tr()),
            None => x.linear(&weight.narrow(1, 0, 3), Some(self.p(&format!("{name}.bias")))),
        };
        out.addmm(&scaled.sin(), &columns(0)).addmm(&scaled.cos(), &columns(1)).view(shape.as_slice())
    }

    /// What the channels after the encoding (`rest`) give layer `name`, its bias included:
    /// `encoded_linear`'s start.
    fn rest_linear(&self, name: &str, octaves: usize, rest: &Tensor) -> Tensor {
        let weight = self.p(&format!("{name}.weight")).narrow(1, 3 + 6 * octaves as i64, rest.size()[rest.dim() - 1]);
        rest.linear(&weight, Some(self.p(&format!("{name}.bias"))))
    }

    /// Pre-norm cross-attention block: `query` (B, d) attends over `tokens` (`mask` (B, M)
    /// true = valid). Returns the updated query and, when given `carried` (a value per token:
    /// (M, c) for shared tokens, (B, M, c) for own ones), its average under the head-averaged
    /// attention weights (B, c) — taken per head, so that the (B, M) average is never formed.
    fn attend(
        &self,
        block: &str,
        query: &Tensor,
        tokens: &Tokens,
        mask: Option<&Tensor>,
        carried: Option<&Tensor>,
    ) -> (Tensor, Option<Tensor>) {
        let (h, d) = (self.config.heads as i64, self.config.width as i64);
        let dh = d / h;
        let b = query.size()[0];
        let scale = 1.0 / (dh as f64).sqrt();
        let q = self.linear(&format!("{block}.attention.q"), &self.norm(&format!("{block}.norm_query"), query)) * scale;
        let weight = |name: &str| self.p(&format!("{block}.attention.{name}.weight"));
        let (attended, weights) = match tokens {
            Tokens::Shared(tokens) => {
                let m = tokens.size()[0];
                let k = self.linear(&format!("{block}.attention.k"), tokens);
                let v = self.linear(&format!("{block}.attention.v"), tokens);
                // One (B x M) product per head (not B broadcast ones).
                let q = q.view([b, h, dh]).permute([1, 0, 2]);
                let (k, v) = (k.view([m, h, dh]).permute([1, 2, 0]), v.view([m, h, dh]).permute([1, 0, 2]));
                let weights = q.matmul(&k).softmax(-1, Kind::Float); // (h, B, M)
                (
                    weights.matmul(&v).permute([1, 0, 2]).reshape([b, d]),
                    carried.map(|c| weights.matmul(c).mean_dim(0, false, Kind::Float)),
                )
            }
            Tokens::Own(_) | Tokens::Projected { .. } => {
                // Each query its own M tokens (B x M of them): the key and value projections
                // (and a `Projected` token's last layer P t + p) move onto the queries' side,
                // M times fewer. Per head, q.(K t + k) = (K^T q).t + q.k, whose last term is
                // the same for every token and cancels in the softmax; sum_m w_m (V t_m + v)
                // = V (sum_m w_m t_m) + v, the weights summing to 1. The tokens are read twice
                // and never projected.
                let (hidden, layer) = match tokens {
                    Tokens::Projected { hidden, layer } => (*hidden, Some(*layer)),
                    Tokens::Own(tokens) | Tokens::Shared(tokens) => (*tokens, None),
                };
                let m = hidden.size()[1];
                let heads = |w: Tensor| w.view([h, dh, -1]); // each head's rows
                let key = heads(match layer {
                    Some(layer) => weight("k").matmul(self.p(&format!("{layer}.weight"))),
                    None => weight("k").shallow_clone(),
                });
                let q = q.view([b, h, dh]).permute([1, 0, 2]).matmul(&key).permute([1, 0, 2]); // (B, h, width of hidden)
                let mut scores = q.matmul(&hidden.transpose(1, 2)); // (B, h, M)
                if let Some(mask) = mask {
                    scores = scores.masked_fill(&mask.logical_not().view([b, 1, m]), -1e9);
                }
                let weights = scores.softmax(-1, Kind::Float);
                let mut mixed = weights.matmul(hidden); // (B, h, width of hidden)
                if let Some(layer) = layer {
                    mixed = self.linear(layer, &mixed);
                }
                let value = heads(weight("v").shallow_clone());
                let attended =
                    mixed.permute([1, 0, 2]).matmul(&value.transpose(1, 2)).permute([1, 0, 2]).reshape([b, d])
                        + self.p(&format!("{block}.attention.v.bias"));
                (attended, carried.map(|c| weights.matmul(c).mean_dim(1, false, Kind::Float)))
            }
        };
        let mut attended = self.linear(&format!("{block}.attention.o"), &attended);
        if let Some(mask) = mask {
            // An anchor with no valid slot at all learns nothing from its neighbourhood.
            attended = attended * mask.any_dim(1, true).to_kind(Kind::Float);
        }
        let x = query + attended;
        let x = &x + self.mlp(&format!("{block}.ffn"), &self.norm(&format!("{block}.norm_ffn"), &x));
        (x, weights)
    }

    /// The 7 parameters -> transforms; `soft` is the soft-argmax displacement (K, 3).
    fn transforms(&self, head: &str, gate: &str, h: &Tensor, soft: &Tensor) -> Transforms {
        let p = self.mlp(head, h);
        let scale = (p.select(1, 0).tanh() * 0.2).exp();
        let v = p.narrow(1, 1, 3);
        let quaternion = Tensor::cat(&[Tensor::ones([p.size()[0], 1], (Kind::Float, self.device)), v], 1);
        let quaternion = &quaternion / quaternion.norm_scalaropt_dim(2, [1], true);
        let translation = p.narrow(1, 4, 3) * 0.05 + soft * self.p(gate);
        Transforms { scale, rotation: rotation_matrices(&quaternion), translation }
    }

    /// Neutral anchor tokens h^0 (K, d) from the anchors and the neutral field.
    fn anchor_tokens(&self, neutral: &NeutralSide) -> (Tensor, Tensor) {
        let k = neutral.anchors.len() as i64;
        let anchors = tensor(&flat(neutral.anchors), &[k, 3], self.device);
        let tokens: Vec<f32> = neutral.anchors.par_iter().flat_map_iter(|a| neutral.field.query(*a)).collect();
        let tokens = tensor(&tokens, &[k, TOKEN_CHANNELS as i64], self.device);
        let h0 = self.mlp_after(
            "anchor",
            self.encoded_linear(
                "anchor.0",
                &anchors,
                self.config.frequencies,
                Some(self.rest_linear("anchor.0", self.config.frequencies, &tokens)),
            ),
        );
        (anchors, h0)
    }

    /// Registers the neutral to one target. `global` are the target's drawn global-token
    /// voxels; `graph` each anchor's `graph_neighbours` nearest anchors (K x that, flat).
    pub fn forward(&self, neutral: &NeutralSide, target: &TokenField, global: &[u32], graph: &[u32]) -> Prediction {
        let (anchors, h0) = self.anchor_tokens(neutral);
        let k = anchors.size()[0];
        let (h, coarse) = if self.config.global_matcher && !global.is_empty() {
            self.global_stage(&anchors, &h0, target, global)
        } else {
            (h0, Transforms::identity(k, self.device))
        };
        let coarse_anchors = &anchors + &coarse.translation;
        let transforms = if self.config.local_matcher {
            let residual = self.local_stage(neutral, &anchors, &coarse_anchors, &h, target, graph);
            coarse.then(&residual)
        } else {
            coarse.then(&Transforms::identity(k, self.device))
        };
        Prediction { coarse, transforms, coarse_anchors }
    }

    fn global_stage(&self, anchors: &Tensor, h0: &Tensor, target: &TokenField, global: &[u32]) -> (Tensor, Transforms) {
        let g = global.len() as i64;
        let positions: Vec<f32> = global.iter().flat_map(|v| voxel::centre(*v)).collect();
        let features: Vec<f32> = global
            .iter()
            .flat_map(|v| target.at(*v).map(<[f32]>::to_vec).unwrap_or_else(|| vec![0.0; TOKEN_CHANNELS]))
            .collect();
        let positions = tensor(&positions, &[g, 3], self.device);
        let features = tensor(&features, &[g, TOKEN_CHANNELS as i64], self.device);
        let tokens = self.mlp_after(
            "global_token",
            self.encoded_linear(
                "global_token.0",
                &positions,
                self.config.frequencies,
                Some(self.rest_linear("global_token.0", self.config.frequencies, &features)),
            ),
        );
        let (h, carried) = self.attend("global", h0, &Tokens::Shared(&tokens), None, Some(&positions));
        let soft = carried.expect("positions were carried") - anchors;
        let coarse = self.transforms("coarse_head", "coarse_gate", &h, &soft);
        (h, coarse)
    }

    fn local_stage(
        &self,
        neutral: &NeutralSide,
        anchors: &Tensor,
        warped: &Tensor,
        h: &Tensor,
        target: &TokenField,
        graph: &[u32],
    ) -> Transforms {
        let k = anchors.size()[0];
        let c = TOKEN_CHANNELS;
        // The neighbourhoods are looked up where the coarse stage put the anchors (no
        // gradient through the lookup; the offsets below carry it).
        let warped_cpu = to_vec(&warped.detach());
        let (slots, slot_features, stencil) = (
            target.slots(self.config.neighbourhood, self.config.snap_radius),
            target.slot_features(neutral.field),
            &self.offsets,
        );
        // Per anchor, its SLOTS slots' voxel centres, validity and row of `slot_features`
        // (the last, a row of zeros, for a masked slot), written in place.
        let zero_row = slot_features.values().len() / (2 * c);
        let (mut centres, mut valid, mut rows) = (
            vec![0.0f32; k as usize * SLOTS * 3],
            vec![false; k as usize * SLOTS],
            vec![zero_row as i64; k as usize * SLOTS],
        );
        centres
            .par_chunks_mut(SLOTS * 3)
            .zip(valid.par_chunks_mut(SLOTS))
            .zip(rows.par_chunks_mut(SLOTS))
            .enumerate()
            .for_each(|(a, ((centres, valid), rows))| {
                let p = [warped_cpu[3 * a], warped_cpu[3 * a + 1], warped_cpu[3 * a + 2]];
                for (slot, voxel) in slots.of(p, stencil).into_iter().enumerate() {
                    let centre = &mut centres[slot * 3..slot * 3 + 3];
                    match voxel {
                        Some(v) => {
                            centre.copy_from_slice(&voxel::centre(v));
                            valid[slot] = true;
                            // A slot's voxel is one of the target's (the zero row otherwise).
                            rows[slot] = slot_features.row(v).map_or(zero_row as i64, |r| r as i64);
                        }
                        None => centre.copy_from_slice(&p),
                    }
                }
            });
        let m = SLOTS as i64;
        let centres = tensor(&centres, &[k, m, 3], self.device);
        let mask = Tensor::from_slice(&valid).view([k, m]).to_device(self.device);
        let rows = Tensor::from_slice(&rows).to_device(self.device);
        // The token MLP's first layer on the slot features, per target voxel (~15k) rather
        // than per slot (60 K): the layer is linear in the concatenation of the offset's
        // encoding and the features, so each slot adds its voxel's row.
        let table: Vec<f32> = slot_features.values().iter().copied().chain(std::iter::repeat_n(0.0, 2 * c)).collect();
        let projected =
            self.rest_linear("local_token.0", 3, &tensor(&table, &[zero_row as i64 + 1, 2 * c as i64], self.device));
        // Each anchor attends over its own slots: done LOCAL_CHUNK anchors at a time, so that
        // the (anchors x 60, d) slot tensors stay in the core's cache instead of each op
        // streaming ~23 MB through memory at K = 3000.
        let chunks: Vec<(Tensor, Tensor)> = (0..k)
            .step_by(LOCAL_CHUNK as usize)
            .map(|start| {
                let len = LOCAL_CHUNK.min(k - start);
                let (mask, warped) = (mask.narrow(0, start, len), warped.narrow(0, start, len));
                let offsets = centres.narrow(0, start, len) - warped.unsqueeze(1);
                // The token MLP's last layer is folded into the attention (`attend`).
                let features = projected.index_select(0, &rows.narrow(0, start * m, len * m));
                let hidden = self
                    .encoded_linear("local_token.0", &(&offsets * (voxel::GRID as f64 / 3.0)), 3, Some(features))
                    .gelu("none");
                let masked_offsets = offsets * mask.unsqueeze(-1).to_kind(Kind::Float);
                let (h, soft) = self.attend(
                    "local",
                    &h.narrow(0, start, len),
                    &Tokens::Projected { hidden: &hidden, layer: "local_token.1" },
                    Some(&mask),
                    Some(&masked_offsets),
                );
                let soft = soft.expect("offsets were carried");
                (h, soft)
            })
            .collect();
        let (h, soft): (Vec<Tensor>, Vec<Tensor>) = chunks.into_iter().unzip();
        let (h, soft) = (Tensor::cat(&h, 0), Tensor::cat(&soft, 0));
        // Anchor-graph self-attention: each anchor over its nearest anchors' tokens, with
        // their relative position.
        let n = self.config.graph_neighbours.min(graph.len() / k.max(1) as usize) as i64;
        let h = if n > 0 {
            let index =
                Tensor::from_slice(&graph.iter().map(|i| i64::from(*i)).collect::<Vec<_>>()).to_device(self.device);
            let neighbours = h.index_select(0, &index).view([k, n, -1]);
            let relative = anchors.index_select(0, &index).view([k, n, 3]) - anchors.unsqueeze(1);
            let tokens = neighbours + self.encoded_linear("graph_position", &relative, self.config.frequencies, None);
            self.attend("graph", &h, &Tokens::Own(&tokens), None, None).0
        } else {
            h
        };
        self.transforms("fine_head", "fine_gate", &h, &soft)
    }
}

/// Each anchor's `k` nearest other anchors (flat K x k), the anchor graph.
pub fn anchor_graph(anchors: &[Vec3], k: usize) -> Vec<u32> {
    let tree = rhpipe_geometry::kdtree::KdTree::new(anchors);
    let k = k.min(anchors.len().saturating_sub(1));
    anchors
        .par_iter()
        .map_init(Vec::new, |out, a| {
            tree.k_nearest(*a, k + 1, out);
            let mut found: Vec<u32> =
                out.iter().map(|(i, _)| *i).filter(|i| anchors[*i as usize] != *a).take(k).collect();
            while found.len() < k {
                found.push(out.last().map_or(0, |(i, _)| *i));
            }
            found
        })
        .flatten_iter()
        .collect()
}
