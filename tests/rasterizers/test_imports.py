"""Every rasterizer module imports on its own (no moomins module imported before it), the
subpackage named ``torch`` never shadows the real torch, and no imports go round in a cycle
(counting imports inside functions too)."""

from __future__ import annotations

import ast
import importlib.util
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import moomins.rasterizers

ROOT = Path(__file__).resolve().parents[2]
MODULES = sorted(
    ["moomins.rasterizers"]
    + [m.name for m in pkgutil.walk_packages(moomins.rasterizers.__path__, "moomins.rasterizers.")]
)

# Each module is imported in a child forked from one interpreter that has imported only torch
# (a fresh interpreter per module would spend seconds on torch each); the child then checks that
# every module of the package holding a global ``torch`` holds the real library
# (moomins.rasterizers itself holds its subpackage under that name).
_FORKED = """
import importlib, os, sys, traceback
import torch
for name in sys.argv[1:]:
    pid = os.fork()
    if pid == 0:
        try:
            importlib.import_module(name)
            for other, module in list(sys.modules.items()):
                if other.startswith("moomins.rasterizers.") and "torch" in vars(module):
                    assert module.torch is torch, other + " holds another torch"
        except BaseException:
            print("while importing", name, file=sys.stderr)
            traceback.print_exc()
            os._exit(1)
        os._exit(0)
    if os.waitpid(pid, 0)[1] != 0:
        sys.exit(1)
"""
# The subpackage first, in an interpreter where nothing has imported torch yet.
_FRESH = """
import moomins.rasterizers.torch.backend as backend, sys, torch
assert backend.torch is torch and sys.modules["torch"].__file__ != backend.__file__
assert torch.Tensor is not None and hasattr(torch, "float32")
"""


def _python(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_the_torch_subpackage_is_listed_and_finds_the_real_torch() -> None:
    assert {"moomins.rasterizers.torch", "moomins.rasterizers.torch.backend",
            "moomins.rasterizers.cpu.abi", "moomins.rasterizers.auto"} <= set(MODULES)
    done = _python("-c", _FRESH)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_every_module_imports_alone() -> None:
    done = _python("-c", _FORKED, *MODULES)
    assert done.returncode == 0, done.stderr[-2000:]


def _imported_modules(name: str) -> set[str]:
    """The moomins modules ``name`` imports, at top level or inside functions."""
    spec = importlib.util.find_spec(name)
    tree = ast.parse(Path(spec.origin).read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:  # ``from package import module`` imports that module
                child = f"{node.module}.{alias.name}"
                found.add(child if importlib.util.find_spec(node.module).submodule_search_locations
                          and _is_module(child) else node.module)
    return {m for m in found if m.startswith("moomins.")}


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def _cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle of ``graph`` (module -> modules it imports), or [] when there is none."""
    state: dict[str, str] = {}  # "open" while on the current path, "done" once fully explored
    path: list[str] = []

    def visit(name: str) -> list[str]:
        state[name] = "open"
        path.append(name)
        for target in sorted(graph.get(name, ())):
            if state.get(target) == "open":
                return path[path.index(target):] + [target]
            if target not in state and (found := visit(target)):
                return found
        state[name] = "done"
        path.pop()
        return []

    for name in sorted(graph):
        if name not in state and (found := visit(name)):
            return found
    return []


def test_no_import_cycles() -> None:
    """No chain of imports leads back to where it started (the old base -> auto -> gsplat_backend
    -> base did, through a function-level import)."""
    graph = {name: _imported_modules(name) for name in [*MODULES, "moomins.registry"]}
    assert "moomins.rasterizers.base" in graph["moomins.rasterizers.torch.backend"]  # the scan sees imports
    assert not _cycle(graph), " -> ".join(_cycle(graph))
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
