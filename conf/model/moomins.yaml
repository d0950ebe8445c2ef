# The MooMIns model (Sec. 4 of the paper) as its schema defines it: every value, and why, is in
# moomins/configs/model.py::ModelConfig. Step counts there are for `reference_steps` training
# steps (2DGS's 30k) and are scaled to trainer.max_steps (moomins/schedule.py).
defaults:
  - base_model
  - _self_
