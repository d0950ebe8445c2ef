# Entry point config of `python -m moomins.train`. Experiments are chosen with
# `+experiment=NAME` (so `experiment` is deliberately not in the defaults list).
defaults:
  - data: synthetic
  - model: moomins
  - rasterizer: auto
  - init: gt_noise
  - segmenter: gt
  - callbacks: default
  - trainer: default
  - _self_

seed: 0
# Short free-text tag shown in the run summary and written to metrics.json.
tag: null
# Resume from a checkpoint of an earlier run of the same config (RUN/tensorboard/checkpoints/
# *.ckpt; the surfel count may have changed since the start).
ckpt_path: null

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
