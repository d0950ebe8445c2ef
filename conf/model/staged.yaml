# The MooMIns model with moomins' staged schedule for short (CPU) runs: the paper's model and
# losses, but (1) a blurred, translation-only coarse phase, after which the albedo is painted
# from the photo through the corrected poses, (2) the surfels' shape held fixed while poses and
# texture fit on the initial low-opacity geometry, and (3) pose rates that decay to 3e-5, not
# 1e-5, so that the poses still move once the shape is free. Measured on the demo (issue 4):
# MRE 5 -> 6-12 deg with the paper's joint schedule over 600 steps, -> <= 2 deg with this one.
# The default model from issue 11's first stops until model=unscaled replaced it: from 5 deg / 30 mm, 1200 steps, on test scenes no one tuned to
# (moomins.synth.sets): 40 dice at 640x480 5.09 -> 1.29 deg by step 800 (model=moomins: -> 5.95),
# 8 dice 4.24 -> 3.98 (moomins: -> 8.0, its mesh falling apart), the demo 4.48 -> 1.70 (moomins
# drifts). Neither reaches issue 11's targets on every scene yet (its note has the table).
defaults:
  - moomins
  - _self_

surfels:
  albedo_init: project
coarse_to_fine:
  translation_only: true
  until_fraction: 0.1
shape_start_fraction: 0.6
lr:
  pose_rotation_final: 3.0e-5
  pose_translation_final: 3.0e-5
