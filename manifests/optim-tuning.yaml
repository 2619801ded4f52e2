# Tunes `optim` on heads no table scores (issue 34, item 4): the fixture generator's heads
# under another seed (11), so neither the default fixture's (seed 7, the demo's and the
# held-out report's) nor any identity the committed network trained on. A sweep over
# register.optim.* on these, scored against their ground truth:
#
#   rhpipe run -m manifest=manifests/optim-tuning.yaml stage=register \
#     'register.optim.fine_iterations=1,2,3' ...
#
# BENCHMARKS.md ("Registration") has the sweep and what it chose.

fixture:
  generate: true
  out: .rhpipe/fixture-tune
  identities: 8
  seed: 11

cache: .rhpipe/cache-tune
shards: 2

ingest:
  root: .rhpipe/fixture-tune/release
  layout: webdataset

import:
  root: .rhpipe/fixture-tune/meshes

filter:
  annotations: [.rhpipe/fixture-tune/annotations.csv]
  policy: majority
  require_complete: true

register:
  methods: [optim]
  ground_truth: .rhpipe/fixture-tune/ground_truth

evaluate:
  image_size: 256
  lpips_weights: .tools/lpips/alex-v0.1.safetensors
