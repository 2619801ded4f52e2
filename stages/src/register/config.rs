//! `register:`'s config, the methods it names and its errors.

use super::*;

/// `register:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegisterConfig {
    /// Methods to run, each giving its own rows (`method` column): `identity`, `optim`,
    /// `reghead`, `reghead_fit`, or a name of `imported` ([`Method`]).
    pub methods: Vec<Method>,
    /// K: anchors on the neutral.
    pub anchors: usize,
    /// N: dense query points on the neutral (the neutral's vertices are queries too).
    pub queries: usize,
    /// Seed of the anchor (and query) draw; each identity draws from its own stream.
    pub anchor_seed: u64,
    /// Ablation: a seed-free farthest-point anchor layout instead of the stochastic draw.
    pub fixed_anchors: bool,
    /// Points sampled on each target for matching (`optim`).
    pub target_samples: usize,
    /// K': anchors per query.
    pub skinning_neighbours: usize,
    /// Normal axis of the skinning covariance relative to the tangential ones.
    pub normal_ratio: f32,
    pub optim: OptimConfig,
    pub reghead: RegheadMethodConfig,
    pub reghead_fit: RegheadFitConfig,
    /// Imported methods: name -> path pattern with `{identity}` and `{expression}`
    /// (`.obj`, `.gltf`, `.glb`), e.g. `predictions/actionmesh/{identity}/{expression}.glb`.
    pub imported: BTreeMap<String, String>,
    /// Voxel feature channels the `optim` matcher compares, besides the segmentation (eye,
    /// mouth). Default (unset): the albedo channels 4-6 of `voxelize.features=geometry`, and
    /// none for a TRELLIS latent, whose channels have no fixed meaning (name them to use them).
    pub feature_channels: Option<Vec<usize>>,
    /// Ground-truth registered blendshapes `<root>/<identity>/<expression>.glb` (fixture).
    pub ground_truth: Option<PathBuf>,
    /// Register only the identities the `reghead` weights were not trained on (needs
    /// `reghead` in `methods`): every method then scores the same held-out heads, and a
    /// training fixture's held-out identities are scored without registering (and
    /// evaluating) its training heads, which `report` would leave out anyway.
    pub held_out_only: bool,
}

impl Default for RegisterConfig {
    fn default() -> Self {
        RegisterConfig {
            methods: vec![Method::NoMotion, Method::Optim],
            anchors: 3000,
            queries: 30000,
            anchor_seed: 4,
            fixed_anchors: false,
            target_samples: 60000,
            skinning_neighbours: 10,
            normal_ratio: 0.5,
            optim: OptimConfig::default(),
            reghead: RegheadMethodConfig::default(),
            reghead_fit: RegheadFitConfig::default(),
            imported: BTreeMap::new(),
            feature_channels: None,
            ground_truth: None,
            held_out_only: false,
        }
    }
}

/// `register.reghead:` — the learned method's weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegheadMethodConfig {
    /// A checkpoint written by the `train` stage (`train.publish`); the default is the
    /// small network committed with rhpipe, trained on fixture identities (see its
    /// `README.md`). Its content is part of `register`'s cache key.
    pub weights: PathBuf,
    /// `cpu` or `cuda`.
    pub device: String,
    /// K for `reghead` and `reghead_fit`; unset: `register.anchors`, the K `optim` is
    /// compared at (the paper's 3000; the committed network, trained at K = 1000, registers
    /// held-out heads better at 3000: BENCHMARKS.md).
    pub anchors: Option<usize>,
}

impl Default for RegheadMethodConfig {
    fn default() -> Self {
        RegheadMethodConfig {
            weights: PathBuf::from("stages/reghead/weights/fixture.safetensors"),
            device: "cpu".into(),
            anchors: None,
        }
    }
}

/// `register.reghead_fit:` — the refinement's own budget (`optim`'s local stage, started
/// from the network's transforms; its other settings are `register.optim`'s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegheadFitConfig {
    /// Iterations of the local stage. One: from the network's prediction the first
    /// iteration reaches the surface, and more only slide along it (the default fixture at
    /// 256²: GT error 0.00627 at 1, 0.00694 at `optim`'s 3, PSNR 26.09 / 26.08).
    pub fine_iterations: usize,
    /// Points sampled on each target for the matches (`register.target_samples` is
    /// `optim`'s): half of `optim`'s 60,000 changes no column by more than 0.06 dB or 1%
    /// and halves the time.
    pub target_samples: usize,
}

impl Default for RegheadFitConfig {
    fn default() -> Self {
        RegheadFitConfig { fine_iterations: 1, target_samples: 30000 }
    }
}

/// A registration method, as `register.methods` and the `method` column name it (parsed
/// once, when the config is read; a name that is none of the built-in methods is an
/// imported one, checked against `register.imported` when the stage validates its config).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "String", into = "String")]
pub enum Method {
    /// The neutral itself for every expression: the do-nothing baseline, named `identity`
    /// (the identity transform; not a head's identity).
    NoMotion,
    /// Anchors fitted to the target by optimisation (`rhpipe_motion::optim`).
    Optim,
    /// The learned feed-forward network (`rhpipe_reghead`).
    Reghead,
    /// `reghead`'s prediction refined towards the target surface by `optim`'s local stage
    /// (started from the network's transforms instead of the global stage's): rhpipe's, not
    /// the paper's — it trades a little time for surface adherence; `reghead` stays the
    /// paper's row.
    RegheadFit,
    /// Predictions read from files (`register.imported`).
    Imported(String),
}

impl Method {
    /// The method a `method` column value names (any other name is an imported one).
    pub fn named(name: &str) -> Method {
        match name {
            "identity" => Method::NoMotion,
            "optim" => Method::Optim,
            "reghead" => Method::Reghead,
            "reghead_fit" => Method::RegheadFit,
            other => Method::Imported(other.to_string()),
        }
    }

    pub fn name(&self) -> &str {
        match self {
            Method::NoMotion => "identity",
            Method::Optim => "optim",
            Method::Reghead => "reghead",
            Method::RegheadFit => "reghead_fit",
            Method::Imported(name) => name,
        }
    }

    /// Whether it moves anchors (and so has a rig, anchors and transforms in its rows).
    pub fn is_anchor_method(&self) -> bool {
        matches!(self, Method::Optim | Method::Reghead | Method::RegheadFit)
    }

    /// Whether it runs the network (and so needs `register.reghead.weights`).
    pub fn uses_network(&self) -> bool {
        matches!(self, Method::Reghead | Method::RegheadFit)
    }
}

impl From<String> for Method {
    fn from(name: String) -> Method {
        Method::named(&name)
    }
}

impl From<Method> for String {
    fn from(method: Method) -> String {
        method.name().to_string()
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl RegisterConfig {
    /// Every imported method of `methods` has its pattern in `imported`.
    pub fn check_methods(&self) -> Result<(), RegisterError> {
        match self.methods.iter().find(|m| matches!(m, Method::Imported(name) if !self.imported.contains_key(name))) {
            Some(unknown) => Err(RegisterError::UnknownMethod(unknown.name().to_string())),
            None => Ok(()),
        }
    }

    /// Whether a method of `methods` runs the network.
    pub(super) fn runs_network(&self) -> bool {
        self.methods.iter().any(Method::uses_network)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error(
        "register.methods names `{0}`: not `identity`, `optim`, `reghead`, `reghead_fit` or a key of register.imported"
    )]
    UnknownMethod(String),
    #[error(
        "register.held_out_only needs `reghead` or `reghead_fit` in register.methods (the weights say which identities were trained on)"
    )]
    HeldOutWithoutReghead,
    #[error("register.reghead.weights: {0}")]
    Weights(#[from] rhpipe_reghead::RegHeadError),
    #[error("Embree: {0}")]
    Embree(#[from] rhpipe_render::EmbreeError),
}
