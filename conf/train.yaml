# Entry point config of `python -m moomins.train`. Every group's schema and defaults are in
# moomins/configs/ (the top level's, seed / tag / ckpt_path, in run.py::TrainConfig).
# Experiments are chosen with `+experiment=NAME` (so `experiment` is deliberately not in the
# defaults list).
defaults:
  - base_train
  - data: synthetic
  - model: unscaled  # the default: see conf/model/unscaled.yaml for the measurements behind it
  - rasterizer: auto
  - init: gt_noise
  - segmenter: gt
  - callbacks: default
  - trainer: default
  - _self_

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
