# Rasterizer backend "gsplat" (see moomins/rasterizers/base.py for the contract).
name: gsplat
