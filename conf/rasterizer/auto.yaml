# Rasterizer backend "auto" (see moomins/rasterizers/base.py for the contract).
defaults:
  - base_rasterizer
  - _self_
