# The training loop's strategies (adc: density control, instance_removal) and the callbacks of
# a run (evaluation, mesh_eval, image_logging, progress_bar), as their schema defines them:
# every value, and why, is in moomins/configs/callbacks.py.
defaults:
  - base_callbacks
  - _self_
