# Rasterizer backend "cpu" (see moomins/rasterizers/base.py for the contract).
name: cpu
