# Rasterizer backend "auto" (see moomins/rasterizers/base.py for the contract).
name: auto
