# `optim` re-tuned on heads no table scores (manifests/optim-tuning.yaml: fixture seed 11),
# one setting at a time from the defaults it had before (coarse_iterations 2; the sweep
# chose 6, today's default):
#
#   rhpipe run -m manifest=manifests/optim-tuning.yaml sweep=manifests/optim-sweep.yaml \
#       report.out=.rhpipe/optim-sweep
#
# writes .rhpipe/optim-sweep/ablation.{md,csv,tex}; BENCHMARKS.md ("Registration") has the
# table and what it chose.

stages: [report]

overrides:
  register.optim.coarse_iterations: 2

variants:
  previous_defaults: {}
  fine_iterations_1: {register.optim.fine_iterations: 1}
  fine_iterations_2: {register.optim.fine_iterations: 2}
  fine_search_radius_0.03: {register.optim.fine_search_radius: 0.03}
  fine_search_radius_0.06: {register.optim.fine_search_radius: 0.06}
  smoothness_0.3: {register.optim.smoothness: 0.3}
  smoothness_0.7: {register.optim.smoothness: 0.7}
  feature_weight_0.25: {register.optim.feature_weight: 0.25}
  feature_weight_1: {register.optim.feature_weight: 1.0}
  coarse_iterations_3: {register.optim.coarse_iterations: 3}
  target_samples_30000: {register.target_samples: 30000}
  # Round 2, around round 1's best (coarse_iterations 3: lowest GT error and first on six
  # of the seven rendered columns).
  coarse_iterations_4: {register.optim.coarse_iterations: 4}
  coarse_iterations_3_fine_search_radius_0.06: {register.optim.coarse_iterations: 3, register.optim.fine_search_radius: 0.06}
  coarse_iterations_3_smoothness_0.3: {register.optim.coarse_iterations: 3, register.optim.smoothness: 0.3}
  coarse_iterations_6: {register.optim.coarse_iterations: 6}
