# @package _global_
# `make demo`: the synthetic die scene at 320x240 with 20 instances (generated once into the
# cache, then reused), from GT poses perturbed by 5 deg / 5 % of the camera distance.
#
# Tuned for a CPU run of ~1000 steps rather than the paper's 30k GPU steps (measured on the
# project's 2-core CPU machine; the numbers are in the issue notes):
# * camera 340 mm from the tray (the generator's default 600 mm leaves the dice 24 px wide,
#   too few pixels of texture for rotations to 2 deg);
# * model=unscaled (conf/model/unscaled.yaml, the default): the paper's model run as the first
#   1000 steps of its 30k schedule, albedo painted from the photo: 4.48 -> 1.05 deg, MTE 5.8 mm,
#   d_c 0.26 mm in 1.6 min (82 s of optimisation), where model=staged gave 1.51 deg in 3.0 min;
# * a sphere at 0.85 x the silhouette radius (init.radius_scale's default; 0.85 gave 1.83 deg
#   after 600 steps here where 1.0 gave 2.50 deg).
defaults:
  - override /data: synthetic
  - override /init: gt_noise
  - override /model: unscaled

tag: demo
data:
  object: die
  instances: 20
  width: 320
  height: 240
  seed: 0
  options:
    distance: 340.0
init:
  rot_deg: 5.0
  trans_rel: 0.05
  radius: silhouette
trainer:
  max_steps: 1000
