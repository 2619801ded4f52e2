# rhpipe's default mapping from ARKit face-tracking coefficients to the RegHead release's
# 10-expression vocabulary (docs/retargeting.md explains every choice). Copy it, edit it and
# pass it as `rhpipe retarget mapping=FILE`.
#
# How a frame's vocabulary weights are made:
#   1. each *signal* is a number from the frame's coefficients:
#      combine(weight * coefficient over `inputs`) * multiplier + offset, clamped to `clamp`
#      (`combine`: sum or max);
#   2. each *group* follows one signal through `keys`, [signal value, vocabulary target]
#      pairs with increasing values: between two keys the two targets share the weight
#      linearly (the in-betweens), below the first / above the last key that key's target is
#      at 1; `null` is the neutral (no target);
#   3. a group with a `base` drives targets that contain the base's motion too (every
#      `close_m_*` eye target also has the mouth closed): its weight `a` on target X adds
#      `a * (X - base)`, i.e. +a on X and -a on the base, so the eye closure does not close
#      the mouth a second time.
# The neutral `open_m_open_e` has the mouth OPEN and the eyes open: a tracked face with its
# jaw at rest is the vocabulary's `close_m_o_e` at weight 1.

signals:
  # ARKit's jawOpen at ~0.6 is a wide-open mouth: that is the neutral's mouth.
  mouth_open: {inputs: {jawOpen: 1.0}, multiplier: 1.6667}
  # Both eyes: the vocabulary's eye targets close both.
  eye_closure: {inputs: {eyeBlinkLeft: 0.5, eyeBlinkRight: 0.5}}
  smile: {inputs: {mouthSmileLeft: 0.5, mouthSmileRight: 0.5}}
  brow_raise: {inputs: {browInnerUp: 0.5, browOuterUpLeft: 0.25, browOuterUpRight: 0.25}}
  # The vocabulary's frown lowers the brows and the mouth corners: either drives it.
  frown: {inputs: {browDownLeft: 1.0, browDownRight: 1.0, mouthFrownLeft: 1.0, mouthFrownRight: 1.0}, combine: max}

groups:
  - {name: mouth, signal: mouth_open, keys: [[0.0, close_m_o_e], [0.5, halfo_m_o_e], [1.0, null]]}
  - name: eyes
    signal: eye_closure
    base: close_m_o_e
    keys: [[0.0, null], [0.25, close_m_0_75o_e], [0.5, close_m_halfo_e], [0.75, close_m_0_25o_e], [1.0, close_m_close_e]]
  - {name: smile, signal: smile, base: close_m_o_e, keys: [[0.0, null], [1.0, close_m_smile]]}
  - {name: brows, signal: brow_raise, base: close_m_o_e, keys: [[0.0, null], [1.0, raise_eyebrows]]}
  - {name: frown, signal: frown, base: close_m_o_e, keys: [[0.0, null], [1.0, frown]]}

# Each vocabulary expression shown on a human face in ARKit coefficients (unlisted: 0): the
# 3D geometric consistency loss of g_psi compares the human rig driven by the tracked
# coefficients with the rig driven by these exemplars, weighted by g_psi's output.
exemplars:
  open_m_open_e: {jawOpen: 0.6}
  halfo_m_o_e: {jawOpen: 0.3}
  close_m_o_e: {}
  close_m_0_75o_e: {eyeBlinkLeft: 0.25, eyeBlinkRight: 0.25}
  close_m_halfo_e: {eyeBlinkLeft: 0.5, eyeBlinkRight: 0.5}
  close_m_0_25o_e: {eyeBlinkLeft: 0.75, eyeBlinkRight: 0.75}
  close_m_close_e: {eyeBlinkLeft: 1.0, eyeBlinkRight: 1.0}
  close_m_smile: {mouthSmileLeft: 1.0, mouthSmileRight: 1.0}
  raise_eyebrows: {browInnerUp: 1.0, browOuterUpLeft: 1.0, browOuterUpRight: 1.0}
  frown: {browDownLeft: 1.0, browDownRight: 1.0, mouthFrownLeft: 1.0, mouthFrownRight: 1.0}
