"""Exports LPIPS (AlexNet, v0.1) weights to the safetensors file rhpipe loads
(`evaluate.lpips_weights`): conv1..5.weight/bias (the torchvision AlexNet trunk) and
lin0..4.weight (the lpips linear heads).

    python scripts/export_lpips_weights.py OUT.safetensors
        standard LPIPS: torchvision's ImageNet AlexNet (from $TORCH_HOME/hub/checkpoints,
        downloaded there by torchvision if missing) + the lpips wheel's v0.1 alex.pth
    python scripts/export_lpips_weights.py OUT.safetensors --random-trunk --seed 0
        the parity fixture of the golden test: lpips.LPIPS(pnet_rand=True) after
        torch.manual_seed(seed) (not standard LPIPS: the trunk is random)

Needs torch, torchvision, lpips==0.1.4 and safetensors (the full torch install).
"""

import argparse

import lpips
import torch
from safetensors.torch import save_file

# Where each AlexNet convolution sits in lpips's five slices (torchvision `features` index).
TRUNK = [("slice1", "0"), ("slice2", "3"), ("slice3", "6"), ("slice4", "8"), ("slice5", "10")]


def tensors_of(model):
    out = {}
    for k, (slice_name, index) in enumerate(TRUNK, start=1):
        conv = getattr(model.net, slice_name)._modules[index]
        out[f"conv{k}.weight"] = conv.weight
        out[f"conv{k}.bias"] = conv.bias
    for k, lin in enumerate(model.lins):
        out[f"lin{k}.weight"] = lin.model[-1].weight
    # The lins share storage with the module list; safetensors needs separate, contiguous copies.
    return {name: t.detach().clone().contiguous().float() for name, t in out.items()}


def build(random_trunk, seed):
    if random_trunk:
        torch.manual_seed(seed)
        return lpips.LPIPS(net="alex", version="0.1", pnet_rand=True, verbose=False).eval()
    return lpips.LPIPS(net="alex", version="0.1", verbose=False).eval()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--random-trunk", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    model = build(args.random_trunk, args.seed)
    save_file(tensors_of(model), args.out, metadata={"net": "alex", "version": "0.1", "trunk": f"random seed {args.seed}" if args.random_trunk else "imagenet"})
    print(args.out)


if __name__ == "__main__":
    main()
