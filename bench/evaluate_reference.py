"""The Python tools people use for the same metrics, on rhpipe's own renders, in one run:
scikit-image (PSNR, SSIM: gaussian window, population covariance), `lpips` 0.1.4 (AlexNet,
with the weights file rhpipe loads when one is given), scipy's cKDTree (visible Chamfer),
numpy (depth error, normal consistency, silhouette IoU).

    python bench/evaluate_reference.py DIR VIEWS SIZE [LPIPS_WEIGHTS.safetensors]

DIR holds, per view i, {i:03}_{target,pred}_{rgb,depth,normal,position}.bin (float32).
Prints one row per measurement, like `rhpipe bench evaluate`.
"""

import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from skimage.metrics import peak_signal_noise_ratio, structural_similarity


def load(d, i, side, what, size, channels):
    a = np.fromfile(d / f"{i:03d}_{side}_{what}.bin", dtype=np.float32)
    return a.reshape(size, size, channels) if channels > 1 else a.reshape(size, size)


def main():
    d, views, size = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    weights = sys.argv[4] if len(sys.argv) > 4 else None
    frames = []
    for i in range(views):
        frames.append({side: {w: load(d, i, side, w, size, c) for w, c in [("rgb", 3), ("depth", 1), ("normal", 3), ("position", 3)]} for side in ("target", "pred")})
    model = None
    if weights:
        import lpips
        import torch
        from safetensors.torch import load_file

        model = lpips.LPIPS(net="alex", version="0.1", pnet_rand=True, verbose=False).eval()
        w = load_file(weights)
        trunk = [("slice1", "0"), ("slice2", "3"), ("slice3", "6"), ("slice4", "8"), ("slice5", "10")]
        with torch.no_grad():
            for k, (s, idx) in enumerate(trunk, start=1):
                conv = getattr(model.net, s)._modules[idx]
                conv.weight.copy_(w[f"conv{k}.weight"])
                conv.bias.copy_(w[f"conv{k}.bias"])
            for k, lin in enumerate(model.lins):
                lin.model[-1].weight.copy_(w[f"lin{k}.weight"])
    started = time.perf_counter()
    for f in frames:
        t, p = f["target"], f["pred"]
        peak_signal_noise_ratio(t["rgb"].astype(np.float64), p["rgb"].astype(np.float64), data_range=1.0)
        structural_similarity(p["rgb"], t["rgb"], gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1)
        if model is not None:
            import torch

            with torch.no_grad():
                model(torch.from_numpy(p["rgb"]).permute(2, 0, 1)[None], torch.from_numpy(t["rgb"]).permute(2, 0, 1)[None], normalize=True)
        ht, hp = np.isfinite(t["depth"]), np.isfinite(p["depth"])
        pt, pp = t["position"][ht], p["position"][hp]
        if len(pt) and len(pp):
            cKDTree(pt).query(pp)[0].mean() + cKDTree(pp).query(pt)[0].mean()
        both = ht & hp
        np.abs(p["depth"][both] - t["depth"][both]).mean()
        np.abs((p["normal"][both] * t["normal"][both]).sum(-1)).mean()
        (both.sum() / (ht | hp).sum())
    elapsed = time.perf_counter() - started
    what = "python metrics only (skimage, lpips, cKDTree, numpy)" if model is not None else "python metrics only (skimage, cKDTree, numpy)"
    print(f"{what:<64} {elapsed:>9.2f}")


if __name__ == "__main__":
    main()
