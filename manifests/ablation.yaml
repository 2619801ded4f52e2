# The paper's Table 2 ablations as one sweep: each variant trains its own network on the
# 256-identity training fixture (same steps, seed and data), then registers and scores it
# on the held-out heads (manifests/train-fixture.yaml's register and evaluate sections).
#
#   rhpipe run -m manifest=manifests/train-fixture.yaml sweep=manifests/ablation.yaml \
#       train.steps=200 report.out=.rhpipe/ablation
#
# writes .rhpipe/ablation/ablation.{md,csv,tex} and each variant's report under
# .rhpipe/ablation/variants/<variant>/ ({variant} below: the variant's label, so with
# train.seed=1,2,3 on the command line each seed's weights are their own file,
# weights/full_train.seed=2.safetensors). "300 anchors" is against the small training
# configuration's K = 1000 (the paper: 3000); each variant registers at the K it trained at.
# "Without segmentation" zeroes the segmentation channels of every token, and the splats'
# segmentation colours come from the tokens: its L_seg is zero, so the variant drops the
# segmentation from the network's input and from the loss alike.

stages: [train, report]

overrides:
  train.publish: .rhpipe/ablation/weights/{variant}.safetensors
  register.reghead.weights: .rhpipe/ablation/weights/{variant}.safetensors
  register.methods: [reghead]
  register.reghead.anchors: 1000

variants:
  full: {}
  fixed_anchors: {train.fixed_anchors: true}
  anchors_300: {train.anchors: 300, register.reghead.anchors: 300}
  without_segmentation: {train.model.segmentation: false}
  without_local_matcher: {train.model.local_matcher: false}
  without_global_matcher: {train.model.global_matcher: false}
  knn_neighbourhood: {train.model.neighbourhood: knn}
