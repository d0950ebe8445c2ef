# Use the masks the scene reader loaded (ground truth for BOP and synthetic scenes).
# The keys and their types: moomins/configs/initialisation.py (base_gt); the values are here.
defaults:
  - base_gt
  - _self_

name: gt
