# @package _global_
# Fig. 5a: SYN1 with sphere geometry from GT poses rotated by exactly 15 deg (translation exact).
defaults:
  - override /init: gt_noise
init:
  rot_deg: 15.0
  trans: 0.0
  trans_rel: null
