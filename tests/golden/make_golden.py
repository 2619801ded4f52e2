"""Golden values for rhpipe's metrics, computed by the reference implementations.

    python tests/golden/make_golden.py            # writes inputs/*.bin and golden.json
    python tests/golden/make_golden.py --check    # recomputes and compares with golden.json

Inputs are generated from a fixed numpy seed and written as raw little-endian float32 /
uint8 files (shapes in golden.json), so the Rust tests need no .npy reader. References:

- PSNR: skimage.metrics.peak_signal_noise_ratio(data_range=1) (= 3DGS utils/image_utils.psnr).
- SSIM, mode 3dgs: gaussian-splatting utils/loss_utils.py::ssim re-implemented in numpy
  (11-tap Gaussian, sigma 1.5, zero padding 5, C1 = 0.01^2, C2 = 0.03^2, mean over H W C).
- SSIM, mode skimage: skimage.metrics.structural_similarity(gaussian_weights=True,
  sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=-1).
- Visible Chamfer: scipy.spatial.cKDTree, Euclidean mean per direction, summed
  (ActionMesh actionbench/chamfer.py); and the squared variant (PyTorch3D).
- Depth error, normal consistency (|cos| and signed), silhouette IoU: numpy, as in PROTOCOL.md.
"""

import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

HERE = Path(__file__).resolve().parent
INPUTS = HERE / "inputs"


def gaussian_window(size=11, sigma=1.5):
    x = np.arange(size, dtype=np.float64) - size // 2
    g = np.exp(-(x**2) / (2 * sigma**2))
    g /= g.sum()
    return np.outer(g, g)


def conv_same_zero(img, window):
    """2-D correlation of one channel with zero padding ("same" size), like F.conv2d(padding=5)."""
    k = window.shape[0]
    p = k // 2
    padded = np.pad(img, p)
    out = np.zeros_like(img)
    for dy in range(k):
        for dx in range(k):
            out += window[dy, dx] * padded[dy : dy + img.shape[0], dx : dx + img.shape[1]]
    return out


def ssim_3dgs(a, b):
    w = gaussian_window()
    c1, c2 = 0.01**2, 0.03**2
    maps = []
    for c in range(a.shape[2]):
        x, y = a[:, :, c].astype(np.float64), b[:, :, c].astype(np.float64)
        mu1, mu2 = conv_same_zero(x, w), conv_same_zero(y, w)
        s11 = conv_same_zero(x * x, w) - mu1 * mu1
        s22 = conv_same_zero(y * y, w) - mu2 * mu2
        s12 = conv_same_zero(x * y, w) - mu1 * mu2
        maps.append(((2 * mu1 * mu2 + c1) * (2 * s12 + c2)) / ((mu1**2 + mu2**2 + c1) * (s11 + s22 + c2)))
    return float(np.mean(maps))


def chamfer(p, g, squared=False):
    dp, _ = cKDTree(g).query(p)
    dg, _ = cKDTree(p).query(g)
    if squared:
        dp, dg = dp**2, dg**2
    return float(dp.mean() + dg.mean())


def make_inputs():
    rng = np.random.default_rng(20261213)
    h, w = 48, 64
    # A smooth image, and a prediction: shifted, noisy, with a patch changed.
    yy, xx = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    base = np.stack([0.5 + 0.4 * np.sin(6 * xx + 2 * yy), 0.5 + 0.3 * np.cos(5 * yy), 0.3 + 0.6 * xx * yy], axis=-1)
    target = np.clip(base, 0, 1).astype(np.float32)
    pred = np.clip(np.roll(base, 2, axis=1) + 0.03 * rng.standard_normal(base.shape), 0, 1)
    pred[10:20, 30:45] = 1.0
    pred = pred.astype(np.float32)
    # Depth / normal / hit maps of two renders.
    hit_t = ((xx - 0.5) ** 2 / 0.16 + (yy - 0.5) ** 2 / 0.2) < 1
    hit_p = ((xx - 0.53) ** 2 / 0.15 + (yy - 0.5) ** 2 / 0.2) < 1
    depth_t = np.where(hit_t, 1.8 + 0.2 * xx + 0.1 * yy, np.inf).astype(np.float32)
    depth_p = np.where(hit_p, 1.8 + 0.2 * xx + 0.1 * yy + 0.01 * rng.standard_normal((h, w)), np.inf).astype(np.float32)
    n_t = rng.standard_normal((h, w, 3))
    n_t /= np.linalg.norm(n_t, axis=-1, keepdims=True)
    n_p = n_t + 0.3 * rng.standard_normal((h, w, 3))
    n_p /= np.linalg.norm(n_p, axis=-1, keepdims=True)
    n_p[::3] *= -1  # flipped winding on some rows: |cos| must not care
    # Point sets (visible first hits of two views).
    pts_t = rng.uniform(-0.5, 0.5, (700, 3))
    pts_p = pts_t[:600] + 0.01 * rng.standard_normal((600, 3))
    return {
        "target_rgb": target, "pred_rgb": pred,
        "depth_target": depth_t, "depth_pred": depth_p,
        "hit_target": hit_t.astype(np.uint8), "hit_pred": hit_p.astype(np.uint8),
        "normal_target": n_t.astype(np.float32), "normal_pred": n_p.astype(np.float32),
        "points_target": pts_t.astype(np.float32), "points_pred": pts_p.astype(np.float32),
    }


def values(arrays):
    t, p = arrays["target_rgb"].astype(np.float64), arrays["pred_rgb"].astype(np.float64)
    both = (arrays["hit_target"] > 0) & (arrays["hit_pred"] > 0)
    either = (arrays["hit_target"] > 0) | (arrays["hit_pred"] > 0)
    dt, dp = arrays["depth_target"].astype(np.float64), arrays["depth_pred"].astype(np.float64)
    nt, np_ = arrays["normal_target"].astype(np.float64), arrays["normal_pred"].astype(np.float64)
    cos = (nt * np_).sum(-1)
    pt, pp = arrays["points_target"].astype(np.float64), arrays["points_pred"].astype(np.float64)
    return {
        "psnr": float(peak_signal_noise_ratio(t, p, data_range=1.0)),
        "psnr_identical": "inf" if not np.isfinite(peak_signal_noise_ratio(t, t, data_range=1.0)) else "finite",
        "ssim_3dgs": ssim_3dgs(p, t),
        "ssim_skimage": float(structural_similarity(p, t, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1)),
        "chamfer": chamfer(pp, pt),
        "chamfer_squared": chamfer(pp, pt, squared=True),
        "depth_error": float(np.abs(dp[both] - dt[both]).mean()),
        "normal_consistency": float(np.abs(cos[both]).mean()),
        "normal_consistency_signed": float(cos[both].mean()),
        "silhouette_iou": float(both.sum() / either.sum()),
    }


def main():
    check = "--check" in sys.argv
    arrays = make_inputs()
    computed = values(arrays)
    if check:
        committed = json.loads((HERE / "golden.json").read_text())["values"]
        bad = {k: (v, committed.get(k)) for k, v in computed.items() if committed.get(k) != v}
        for name, array in arrays.items():
            if (INPUTS / f"{name}.bin").read_bytes() != np.ascontiguousarray(array).tobytes():
                bad[name] = "input bytes differ"
        if bad:
            print(json.dumps(bad, indent=1))
            sys.exit(1)
        print("golden values reproduced")
        return
    INPUTS.mkdir(exist_ok=True)
    shapes = {}
    for name, array in arrays.items():
        (INPUTS / f"{name}.bin").write_bytes(np.ascontiguousarray(array).tobytes())
        shapes[name] = {"shape": list(array.shape), "dtype": str(array.dtype)}
    (HERE / "golden.json").write_text(json.dumps({"inputs": shapes, "values": computed}, indent=1) + "\n")
    print(json.dumps(computed, indent=1))


if __name__ == "__main__":
    main()
