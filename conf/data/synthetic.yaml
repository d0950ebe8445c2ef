# A scene made by moomins.synth, generated into a cache folder the first time and reused; the
# keys and their defaults are in moomins/datamodules/readers/synthetic.py::SyntheticOptions.
defaults:
  - base_synthetic
  - _self_
