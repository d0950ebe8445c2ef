# @package _global_
# SYN1 analogue, fully zero-shot (the paper's Table 2 protocol): the synthetic die scene
# (640x480, 40 textured 12-sided dice) segmented offline (segmenter=classical) and
# initialised from the masked instances alone (init=sfm, SfM units, Sim(3) evaluation). The
# method never sees the ground truth; the evaluation matches the new masks to the GT ones by
# IoU and aligns the poses by Sim(3).
defaults:
  - override /data: synthetic
  - override /init: sfm
  - override /segmenter: classical
  - override /model: moomins  # what the experiment was developed with (the default is staged since issue 11)

tag: syn1
data:
  object: die
  instances: 40
  width: 640
  height: 480
  seed: 0
trainer:
  max_steps: 3000  # the size it was developed at (the trainer's default was 3000 then)
