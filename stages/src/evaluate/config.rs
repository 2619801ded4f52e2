//! `evaluate:`'s config, the LPIPS network it loads and the protocol it records.

use super::*;

/// `evaluate:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvaluateConfig {
    /// Side of the evaluation renders, pixels (the protocol's 8 views).
    pub image_size: u32,
    /// SSIM's convention: `3dgs` (zero-padded "same" map, the paper's) or `skimage` (the
    /// border cropped).
    pub ssim_mode: SsimMode,
    /// PyTorch3D's squared Chamfer instead of ActionMesh's Euclidean one.
    pub chamfer_squared: bool,
    /// Signed normal consistency instead of |cos|.
    pub normals_signed: bool,
    /// Local amplitude is measured against this expression.
    pub reference_expression: String,
    /// Active-pixel thresholds of the local amplitude: depth (canonical units) and RGB.
    pub amplitude_tau_depth: f64,
    pub amplitude_tau_rgb: f64,
    /// LPIPS AlexNet v0.1 weights (safetensors); none configured: LPIPS is missing.
    pub lpips_weights: Option<PathBuf>,
    /// Feed LPIPS [0, 1] images unmapped: only to reproduce tables that skipped `2x - 1`.
    pub lpips_legacy_01_input: bool,
    /// Where LPIPS runs: `cpu` or `cuda`.
    pub device: LpipsDevice,
    /// Side of the front-view thumbnails kept for the report's contact sheets.
    pub thumbnail_size: u32,
}

impl Default for EvaluateConfig {
    fn default() -> Self {
        EvaluateConfig {
            image_size: 512,
            ssim_mode: SsimMode::Gs3d,
            chamfer_squared: false,
            normals_signed: false,
            reference_expression: "close_m_o_e".into(),
            amplitude_tau_depth: 0.002,
            amplitude_tau_rgb: 0.05,
            lpips_weights: None,
            lpips_legacy_01_input: false,
            device: LpipsDevice::Cpu,
            thumbnail_size: 160,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LpipsDevice {
    Cpu,
    Cuda,
}

#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    #[error("Embree: {0}")]
    Embree(#[from] rhpipe_render::EmbreeError),
    #[error(transparent)]
    Lpips(#[from] rhpipe_lpips::LpipsError),
    #[error(
        "evaluate.device=cuda, but this libtorch sees no CUDA device (install a CUDA torch wheel, or use device=cpu)"
    )]
    NoCuda,
}

/// The LPIPS model of a shard, or why there is none.
pub fn load_lpips(config: &EvaluateConfig) -> Result<Option<rhpipe_lpips::Lpips>, EvaluateError> {
    let Some(path) = &config.lpips_weights else { return Ok(None) };
    if !rhpipe_lpips::AVAILABLE {
        // The manifests name the weights setup.sh writes; a build without libtorch still
        // evaluates everything else, and its tables say why LPIPS is missing.
        tracing::warn!(
            "evaluate.lpips_weights is set, but this rhpipe was built without the `torch` feature: no LPIPS"
        );
        return Ok(None);
    }
    let device = match config.device {
        LpipsDevice::Cpu => rhpipe_lpips::Device::Cpu,
        LpipsDevice::Cuda => rhpipe_lpips::cuda_device().ok_or(EvaluateError::NoCuda)?,
    };
    Ok(Some(rhpipe_lpips::Lpips::load(path, device)?))
}

/// The protocol a result was computed under; the report refuses to mix protocols.
pub fn protocol(config: &EvaluateConfig, lpips_status: &str) -> String {
    serde_json::json!({
        "views": ViewSet::Evaluation.angles(),
        "resolution": config.image_size,
        "camera": {"radius": rhpipe_geometry::camera::CAMERA_RADIUS, "vfov_deg": rhpipe_geometry::camera::CAMERA_VFOV_DEG},
        "background": "white",
        "ssim": config.ssim_mode,
        "lpips": match (lpips_status == "ok", config.lpips_legacy_01_input) {
            (false, _) => "missing",
            (true, false) => "alex-v0.1, inputs 2x-1",
            (true, true) => "alex-v0.1, legacy [0,1] inputs",
        },
        "chamfer": if config.chamfer_squared { "squared (PyTorch3D)" } else { "euclidean, mean per direction, summed (ActionMesh)" },
        "normals": if config.normals_signed { "signed cos, interpolated normals" } else { "abs cos, interpolated normals" },
        "alignment": "neutral-to-neutral similarity per identity and method",
        "amplitude": {"reference": config.reference_expression, "active": "ground-truth pair", "tau_depth": config.amplitude_tau_depth, "tau_rgb": config.amplitude_tau_rgb, "regions": "voxel seg > 0.5 at the target's first hits"},
    })
    .to_string()
}

pub(super) fn lpips_status(config: &EvaluateConfig) -> String {
    match &config.lpips_weights {
        _ if !rhpipe_lpips::AVAILABLE => {
            "missing: this rhpipe was built without the `torch` feature, so it has no LPIPS".into()
        }
        None => "missing: no LPIPS weights configured (evaluate.lpips_weights; scripts/setup.sh writes the real \
                 ones to .tools/lpips/alex-v0.1.safetensors)"
            .into(),
        Some(_) => "ok".into(),
    }
}
