"""Every module of the package imports on its own, in a fresh interpreter, and no imports go
round in a cycle (imports inside functions count too).

"On its own": each module is imported in a child process forked from an interpreter that has
imported the heavy third-party libraries only (a plain fresh interpreter per module would spend
seconds on torch and Lightning each), so no other moomins module is loaded before it and a
module that works only because another one was imported first fails here.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import moomins

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted(["moomins"] + [m.name for m in pkgutil.walk_packages(moomins.__path__, "moomins.")])

_FORKED = """
import importlib, os, sys, traceback
import numpy, torch, lightning, hydra, omegaconf, scipy, cv2, trimesh, kornia, skimage, plyfile  # shared by all children
import lightning.pytorch.loggers, tensorboard
assert not [m for m in sys.modules if m == "moomins" or m.startswith("moomins.")]
failed = []
for name in sys.argv[1:]:
    pid = os.fork()
    if pid == 0:
        try:
            importlib.import_module(name)
        except BaseException:
            print("while importing", name, file=sys.stderr)
            traceback.print_exc()
            os._exit(1)
        os._exit(0)
    if os.waitpid(pid, 0)[1] != 0:
        failed.append(name)
if failed:
    print("failed:", " ".join(failed), file=sys.stderr)
    sys.exit(1)
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_every_module_imports_alone() -> None:
    assert len(MODULES) > 100 and "moomins.models.system" in MODULES and "moomins.init.sfm.initialiser" in MODULES
    done = subprocess.run([sys.executable, "-c", _FORKED, *MODULES], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def imported_modules(name: str) -> set[str]:
    """The moomins modules ``name`` imports, at top level or inside functions (``from package
    import module`` counts as importing that module)."""
    spec = importlib.util.find_spec(name)
    tree = ast.parse(Path(spec.origin).read_text())
    package = name if spec.submodule_search_locations else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            for alias in node.names:
                child = f"{base}.{alias.name}"
                found.add(child if _is_module(child) else base)
    return {m for m in found if m == "moomins" or m.startswith("moomins.")}


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle of ``graph`` (module -> modules it imports), or [] when there is none.
    A package importing its own submodules (``__init__`` re-exports) is not a cycle by itself;
    a submodule importing back into its package's ``__init__`` while the package imports it is."""
    state: dict[str, str] = {}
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


def test_the_cycle_finder_finds_cycles() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_no_import_cycles() -> None:
    graph = {name: imported_modules(name) - {name} for name in MODULES}
    assert "moomins.rasterizers.base" in graph["moomins.models.system"] or \
        "moomins.rasterizers" in graph["moomins.models.system"]  # the scan sees imports
    cycle = find_cycle(graph)
    assert not cycle, " -> ".join(cycle)
