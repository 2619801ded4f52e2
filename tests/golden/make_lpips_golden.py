"""LPIPS golden values: `lpips` 0.1.4 (AlexNet, v0.1) with pnet_rand=True after
torch.manual_seed(0) on the golden images of make_golden.py; the same weights exported to
tests/golden/lpips_alex_rand_seed0.safetensors for rhpipe to load.

    python tests/golden/make_lpips_golden.py            # writes the weights and lpips.json
    python tests/golden/make_lpips_golden.py --check    # recomputes and compares

Needs the full torch install (tests/golden/requirements-lpips.txt), not the light libtorch
of .venv-torch: `import torch` needs its CUDA runtime packages even on a CPU.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent / "scripts"))
from export_lpips_weights import build, tensors_of  # noqa: E402

WEIGHTS = HERE / "lpips_alex_rand_seed0.safetensors"


def image(name):
    shape = json.loads((HERE / "golden.json").read_text())["inputs"][name]["shape"]
    a = np.frombuffer((HERE / "inputs" / f"{name}.bin").read_bytes(), dtype=np.float32).reshape(shape)
    return torch.from_numpy(a.copy()).permute(2, 0, 1)[None]


def main():
    model = build(random_trunk=True, seed=0)
    pred, target = image("pred_rgb"), image("target_rgb")
    with torch.no_grad():
        values = {
            "lpips": float(model(pred, target, normalize=True).item()),
            "lpips_legacy_01_input": float(model(pred, target, normalize=False).item()),
            "lpips_identical": float(model(target, target, normalize=True).item()),
        }
    if "--check" in sys.argv:
        committed = json.loads((HERE / "lpips.json").read_text())
        from safetensors.torch import load_file
        stored = load_file(WEIGHTS)
        same_weights = all(torch.equal(stored[k], v) for k, v in tensors_of(model).items())
        if committed != values or not same_weights:
            print(json.dumps({"computed": values, "committed": committed, "same_weights": same_weights}, indent=1))
            sys.exit(1)
        print("lpips golden values reproduced")
        return
    from safetensors.torch import save_file
    save_file(tensors_of(model), str(WEIGHTS), metadata={"net": "alex", "version": "0.1", "trunk": "random seed 0"})
    (HERE / "lpips.json").write_text(json.dumps(values, indent=1) + "\n")
    print(json.dumps(values, indent=1))


if __name__ == "__main__":
    main()
