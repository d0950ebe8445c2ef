"""Compile the CPU rasterizer's C++ sources into a shared library on first use, cache it, load it.

The library is plain C++ with OpenMP pragmas and a C ABI, called through ctypes with structs of
torch tensors' data pointers (``abi.py``): no torch headers, so a build takes seconds instead of
the tens of seconds ``torch.utils.cpp_extension`` spends on ``torch/extension.h``, and the cached
library does not depend on torch's ABI.

Cache: ``$MOOMINS_CACHE_DIR`` (default ``$XDG_CACHE_HOME/moomins`` or ``~/.cache/moomins``)
``/cpu_rasterizer/<hash>/``, the hash covering the sources and headers (``raster_abi.h``, the
structs, included), the compiler and its version, and the flags. Flags are tried in order (native
SIMD, then portable, then portable without OpenMP) so a CPU or compiler that rejects one still
builds. ``$MOOMINS_CXX`` (else ``$CXX``, else ``g++``/``c++``) names the compiler.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from moomins.errors import BackendUnavailableError
from moomins.rasterizers.cpu.abi import declare

SOURCE_DIR = Path(__file__).resolve().parent
SOURCES = ("raster_api.cpp", "raster_project.cpp", "raster_prepare.cpp", "raster_forward.cpp",
           "raster_backward.cpp")
HEADERS = ("raster_abi.h", "raster_common.h", "raster_plan.h")
LIBRARY_NAME = "libmoomins_cpu_raster.so"

# No -ffast-math: the kernels rely on IEEE comparisons (finite-math would drop them); the flags
# below only let the compiler vectorise (no errno from libm, no trapping). -ffp-contract=off:
# every expression rounds as written, so the one pair evaluation (raster_common.h) gives the same
# bits in each loop that inlines it (forward and backward, narrow and full-width rows); with FMA
# contraction GCC fused differently per loop, so a pair near the alpha cut could count in one
# pass and not the other. It cost 0-8 % (interleaved, 2-core AVX2 EPYC).
_BASE = ["-O3", "-std=c++17", "-fPIC", "-shared", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=off"]
FLAG_SETS: tuple[tuple[str, ...], ...] = (
    (*_BASE, "-march=native", "-mprefer-vector-width=512", "-fopenmp"),
    (*_BASE, "-march=native", "-fopenmp"),
    (*_BASE, "-fopenmp"),
    (*_BASE, "-fopenmp-simd"),
)


@dataclass
class BuiltLibrary:
    """A loaded library and how it was made."""

    lib: ctypes.CDLL
    path: Path
    compiler: str
    flags: tuple[str, ...]
    seconds: float  # compile time, 0.0 when it came from the cache


_lock = threading.Lock()
_cache: dict[tuple[str, str], "BuiltLibrary | BackendUnavailableError"] = {}
_announced: set[str] = set()


def cache_root() -> Path:
    """Where compiled libraries are kept."""
    explicit = os.environ.get("MOOMINS_CACHE_DIR")
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "moomins"


def find_compiler() -> Optional[str]:
    """The C++ compiler to use, or None when none is on PATH."""
    for candidate in (os.environ.get("MOOMINS_CXX"), os.environ.get("CXX"), "g++", "c++", "clang++"):
        if not candidate:
            continue
        resolved = shutil.which(candidate)
        if resolved:
            return resolved
        if os.environ.get("MOOMINS_CXX") == candidate:
            return candidate  # named explicitly: let the build fail with its own message
    return None


def load_library(compiler: Optional[str] = None, cache_dir: Optional[Path] = None) -> BuiltLibrary:
    """The compiled library, building it when no cached copy matches; memoised per process.

    Raises :class:`BackendUnavailableError` (once per process and setting, then from the memo)
    when no compiler is found or every flag set fails.
    """
    compiler = compiler or find_compiler()
    root = Path(cache_dir) if cache_dir is not None else cache_root()
    key = (str(compiler), str(root))
    with _lock:
        known = _cache.get(key)
        if known is None:
            try:
                known = _build_or_load(compiler, root)
            except BackendUnavailableError as error:
                known = error
            _cache[key] = known
    if isinstance(known, BackendUnavailableError):
        raise known
    return known


def forget() -> None:
    """Drop the per-process memo (tests use it to exercise the build paths again)."""
    with _lock:
        _cache.clear()


def _build_or_load(compiler: Optional[str], root: Path) -> BuiltLibrary:
    if compiler is None:
        raise BackendUnavailableError(
            "the cpu rasterizer needs a C++ compiler (g++ or clang++ on PATH, or MOOMINS_CXX); "
            "none was found. Install one (e.g. apt-get install g++) or choose rasterizer=torch."
        )
    version = _compiler_version(compiler)
    failures: list[str] = []
    for flags in FLAG_SETS:
        digest = _digest(compiler, version, flags)
        target = root / "cpu_rasterizer" / digest / LIBRARY_NAME
        if target.exists():
            try:
                return _open(target, compiler, flags, 0.0)
            except OSError as error:  # a stale or foreign file: rebuild it
                failures.append(f"cached {target} failed to load: {error}")
        seconds, message = _compile(compiler, flags, target)
        if message is None:
            try:
                return _open(target, compiler, flags, seconds)
            except OSError as error:
                message = f"built but failed to load: {error}"
        failures.append(f"{' '.join(flags)}: {message}")
    detail = "\n".join(f"  - {line}" for line in failures)
    raise BackendUnavailableError(
        f"the cpu rasterizer failed to build with {compiler}; choose rasterizer=torch or fix the "
        f"compiler. Attempts:\n{detail}"
    )


def _compiler_version(compiler: str) -> str:
    try:
        done = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError) as error:
        return f"unavailable: {error}"
    return done.stdout.splitlines()[0] if done.returncode == 0 and done.stdout else "unknown"


def _digest(compiler: str, version: str, flags: tuple[str, ...]) -> str:
    sha = hashlib.sha256()
    for name in (*HEADERS, *SOURCES):
        sha.update(name.encode())
        sha.update((SOURCE_DIR / name).read_bytes())
    sha.update(compiler.encode())
    sha.update(version.encode())
    sha.update(" ".join(flags).encode())
    # -march=native means "this CPU": a cache shared across machines must not mix them.
    if any("native" in flag for flag in flags):
        sha.update(_cpu_signature().encode())
    return sha.hexdigest()[:16]


def _cpu_signature() -> str:
    """The CPU model and its feature flags (two VMs may share a model name but not the flags)."""
    import platform

    found: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                key = line.split(":", 1)[0].strip()
                if key in ("model name", "flags", "Features", "CPU part") and key not in found:
                    found[key] = line
    except OSError:
        pass
    return "".join(found.values()) or platform.machine() + platform.processor()


def _compile(compiler: str, flags: tuple[str, ...], target: Path) -> tuple[float, Optional[str]]:
    """Compile the sources in parallel (one compiler process each, then one link) into a
    temporary directory beside ``target``, and move the library in place atomically (several
    processes may build at once). Returns (seconds, None) or (seconds, error message)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    compile_flags = [f for f in flags if f != "-shared"]
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        objects = [str(Path(tmp) / (Path(source).stem + ".o")) for source in SOURCES]
        try:
            jobs = [
                subprocess.Popen(
                    [compiler, *compile_flags, "-c", "-I", str(SOURCE_DIR), str(SOURCE_DIR / source), "-o", obj],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                )
                for source, obj in zip(SOURCES, objects)
            ]
        except OSError as error:
            return time.perf_counter() - start, f"could not run {compiler}: {error}"
        failure = None
        for job in jobs:
            try:
                _, err = job.communicate(timeout=600)
            except subprocess.TimeoutExpired:
                job.kill()
                _, err = job.communicate()
            if job.returncode != 0 and failure is None:
                failure = "; ".join(err.strip().splitlines()[-3:]) or f"exit status {job.returncode}"
        if failure is not None:
            return time.perf_counter() - start, failure
        library = str(Path(tmp) / LIBRARY_NAME)
        try:
            done = subprocess.run([compiler, *flags, *objects, "-o", library], capture_output=True, text=True,
                                  timeout=600)
        except (OSError, subprocess.SubprocessError) as error:
            return time.perf_counter() - start, f"could not link with {compiler}: {error}"
        if done.returncode != 0:
            tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
            return time.perf_counter() - start, "; ".join(tail) or f"exit status {done.returncode}"
        os.replace(library, target)
    return time.perf_counter() - start, None


def _open(path: Path, compiler: str, flags: tuple[str, ...], seconds: float) -> BuiltLibrary:
    lib = ctypes.CDLL(str(path))
    declare(lib)
    built = BuiltLibrary(lib=lib, path=path, compiler=compiler, flags=flags, seconds=seconds)
    _announce(built)
    return built


def _announce(built: BuiltLibrary) -> None:
    """Print the compiler and flags once per process (the issue asks for it; it is also what a
    user needs to see when the library behaves differently on another machine)."""
    if str(built.path) in _announced:
        return
    _announced.add(str(built.path))
    how = f"compiled in {built.seconds:.1f} s" if built.seconds > 0 else "loaded from cache"
    print(
        f"moomins cpu rasterizer: {how}: {built.compiler} {' '.join(built.flags)} -> {built.path}",
        file=sys.stderr,
    )
