"""numpy's retargeting, the way a Python pipeline does it: g_psi's MLP as matrix products
per frame (batch 1: a live tracker gives one frame at a time) and the blend as
`base + w @ deltas`. Usage: retarget_reference.py G_PSI.json DIR TARGETS, DIR holding
base.f32, deltas.f32, inputs.f32 (little-endian float32); prints "g_psi_fps full_fps"."""
import json
import sys
import time

import numpy as np

model = json.load(open(sys.argv[1]))
directory, targets = sys.argv[2], int(sys.argv[3])
layers = [(np.asarray(l["weight"], np.float32), np.asarray(l["bias"], np.float32)) for l in model["layers"]]
base = np.fromfile(f"{directory}/base.f32", np.float32)
deltas = np.fromfile(f"{directory}/deltas.f32", np.float32).reshape(targets, -1)
inputs = np.fromfile(f"{directory}/inputs.f32", np.float32).reshape(-1, 51)


def g_psi(x):
    for i, (w, b) in enumerate(layers):
        x = w @ x + b
        if i + 1 < len(layers):
            x = np.maximum(x, 0.0)
    return x


start = time.perf_counter()
for x in inputs:
    g_psi(x)
model_fps = len(inputs) / (time.perf_counter() - start)
frames = 600
start = time.perf_counter()
for x in inputs[:frames]:
    positions = base + g_psi(x) @ deltas
full_fps = frames / (time.perf_counter() - start)
print(f"{model_fps:.1f} {full_fps:.1f}")
