# A scene made by moomins.synth, generated into a cache folder the first time and reused; the
# keys and their defaults are in moomins/configs/data.py::SyntheticDataConfig.
defaults:
  - base_synthetic
  - _self_
