# A BOP scene folder (single-sensor or XYZ-IBD multi-sensor layout); the keys and their
# defaults are in moomins/configs/data.py::BopDataConfig (data.scene_dir is required).
defaults:
  - base_bop
  - _self_
