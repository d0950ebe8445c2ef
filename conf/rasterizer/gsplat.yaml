# Rasterizer backend "gsplat" (see moomins/rasterizers/base.py for the contract).
defaults:
  - base_rasterizer
  - _self_

name: gsplat
