# The paper's model and rates (conf/model/paper.yaml), run as the FIRST trainer.max_steps steps of
# its 30k-step schedule rather than the whole schedule compressed into them (schedule_scale 1:
# the rates decay, density control densifies and the loss terms start at the paper's own steps),
# with the albedo painted from the photo through the initial poses before the first step.
#
# Why (issue 11, measured on this project's 2-core CPU, from GT + 5 deg / 30 mm, 1200 steps):
# compressed into a CPU run, the paper's schedule decays its pose rates 100x and densifies every
# few steps, and the poses drift; its first steps run at rates near the start and a small, slowly
# growing object, 2.5-3x cheaper per step than the staged schedule's (8 dice: 94 s against 264 s
# for 1200 steps). On the dev scenes: demo 1.05 deg (staged 1.51), 8 dice 2.17 / 2.08 deg
# (staged 2.67 / 3.40; unpainted 3.99 on the first: painting keeps two instances from drifting
# into a wrong minimum while the sphere is featureless), 40 dice 0.85 deg by step 1100.
# The rotation rate is 3e-4, not the paper's 1e-3 (decaying to 1e-5 over the 30k steps, as the
# paper's): at 1e-3 the metal piles drift (nuts 5.05 -> 8.99 deg, bushings 4.66 -> 10.56, 4.35
# with their symmetry), at 3e-4 they do not (2.09; 4.98, sym 3.06), and the 8 dice end about
# where they were (1.68 / 2.24 / 2.30 against 2.17 / 1.69 / 2.08 at 1e-3, 1200 steps).
defaults:
  - paper
  - _self_

schedule_scale: 1.0
surfels:
  albedo_init: project
lr:
  pose_rotation: 3.0e-4
