# A BOP scene folder (single-sensor or XYZ-IBD multi-sensor layout); the keys and their
# defaults are in moomins/datamodules/readers/bop.py::BopOptions (data.scene_dir is required).
defaults:
  - base_bop
  - _self_
