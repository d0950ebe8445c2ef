# Lightning Trainer arguments (manual optimisation: one optimiser step per training step); the
# values are the schema's, moomins/configs/run.py::TrainerConfig.
defaults:
  - base_trainer
  - _self_
