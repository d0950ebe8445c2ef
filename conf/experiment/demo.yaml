# @package _global_
# `make demo`: the synthetic die scene at 320x240 with 20 instances (generated once into the
# cache, then reused), from GT poses perturbed by 5 deg / 5 % of the camera distance.
defaults:
  - override /data: synthetic
  - override /init: gt_noise

tag: demo
data:
  object: die
  instances: 20
  width: 320
  height: 240
  seed: 0
init:
  rot_deg: 5.0
  trans_rel: 0.05
trainer:
  max_steps: 600
