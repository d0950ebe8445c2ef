# Rasterizer backend "cpu" (see moomins/rasterizers/base.py for the contract).
defaults:
  - base_rasterizer
  - _self_

name: cpu
