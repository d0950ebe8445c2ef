# Rasterizer backend "torch" (see moomins/rasterizers/base.py for the contract).
name: torch
