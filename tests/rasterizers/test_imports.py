"""The subpackage ``moomins.rasterizers.torch`` never shadows the real torch library (that every
module imports alone and that no imports go round in a cycle is tests/test_imports.py's)."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import moomins.rasterizers

ROOT = Path(__file__).resolve().parents[2]
MODULES = sorted(
    ["moomins.rasterizers"]
    + [m.name for m in pkgutil.walk_packages(moomins.rasterizers.__path__, "moomins.rasterizers.")]
)

# In an interpreter where nothing has imported torch yet: the subpackage first, then every
# rasterizer module; each module holding a global ``torch`` must hold the real library
# (moomins.rasterizers itself holds its subpackage under that name).
_FRESH = """
import importlib, sys
import moomins.rasterizers.torch.backend as backend
import torch
assert backend.torch is torch and sys.modules["torch"].__file__ != backend.__file__
assert torch.Tensor is not None and hasattr(torch, "float32")
for name in sys.argv[1:]:
    module = importlib.import_module(name)
    if name != "moomins.rasterizers" and "torch" in vars(module):
        assert module.torch is torch, name + " holds another torch"
"""


def test_the_torch_subpackage_is_listed_and_finds_the_real_torch() -> None:
    assert {"moomins.rasterizers.torch", "moomins.rasterizers.torch.backend",
            "moomins.rasterizers.cpu.abi", "moomins.rasterizers.auto"} <= set(MODULES)
    done = subprocess.run([sys.executable, "-c", _FRESH, *MODULES], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
