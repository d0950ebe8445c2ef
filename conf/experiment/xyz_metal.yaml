# @package _global_
# The paper's XYZ protocol (Table 2, XYZ1-5) on the synthetic metal pile: 640x480, 30 reflective metal parts in a pile,
# ground-truth poses perturbed by exactly 5 deg and 30 mm, sphere geometry, SE(3) scale known
# (the evaluation still aligns by Sim(3), as evo does for the paper's numbers).
defaults:
  - override /data: synthetic
  - override /init: gt_noise
  - override /model: staged

tag: xyz_metal
data:
  object: metal
  instances: 30
  width: 640
  height: 480
  seed: 0
init:
  rot_deg: 5.0
  trans: 30.0
  trans_rel: null
trainer:
  max_steps: 800
