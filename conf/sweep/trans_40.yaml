# @package _global_
# Fig. 5b: SYN1 with sphere geometry from GT poses shifted by exactly 40 mm (rotation exact).
defaults:
  - override /init: gt_noise
init:
  rot_deg: 0.0
  trans: 40.0
  trans_rel: null
