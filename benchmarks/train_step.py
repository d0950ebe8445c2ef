"""Where the time of one training step goes, stage by stage, against a baseline checkout in the same run.

    python benchmarks/train_step.py                                   # this checkout only
    python benchmarks/train_step.py --baseline /tmp/step_base         # and the base commit, interleaved
    python benchmarks/train_step.py --scenes demo --surfels 2000 --steps 50
    python benchmarks/train_step.py --baseline /tmp/step_base --whole-run   # + steps/s of a whole demo run

Each measurement is one worker process (this file with ``--worker``) run with ``PYTHONPATH`` set to
a checkout, so the checkout of the base commit (``git worktree add /tmp/step_base <sha>``) runs
exactly the same measurement, config, seed and surfel count; workers of the two checkouts
alternate, so that a change in the machine's load hits both.

A worker composes the experiment's config (``+experiment=demo``: 320x240, 20 dice;
``+experiment=xyz_die``: 640x480, 40 dice), builds the system as a run does, grows the canonical
set to the surfel count by splitting every surfel (``optim_ops.split``, what density control
does) and runs a real ``Trainer.fit`` of warm-up + measured steps. The schedule is the
experiment's, except that every part of a late step is on from step 0 (no blur, shape free,
specular shading, every loss term; density control gathers and densifies with its cap at the
surfel count, and prunes nothing by opacity), so the step measured is the costliest one a run
repeats. Every stage is timed by a wrapper around the method that does it (exclusive time; what
a stage calls inside another stage counts for the outer one, except the rasterizer's backward
inside the backward and logging anywhere; building the step's pixel domain and gathering the
G-buffer onto it fall in "Lightning + rest"); "Lightning + rest" is the step's wall time (from
one ``on_train_batch_end`` to the next) minus the stages. The table gives the median
milliseconds over the measured steps.

The machine is shared: absolute times move with its load (printed before and after each worker);
compare the two checkouts by their ratio, measured together. Never part of the test pass.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Optional

SCENES = {"demo": "+experiment=demo", "xyz_die": "+experiment=xyz_die"}
# Every part of a late training step on from step 0 (see the module docstring).
STEADY_OVERRIDES = [
    "model.coarse_to_fine.until_fraction=0", "model.shape_start_fraction=0", "model.diffuse_warmup_steps=0",
    "model.loss.start.normal=0", "model.loss.start.distortion=0", "callbacks.mesh_eval.enabled=false",
    # No opacity pruning: the demo's surfels start at opacity 0.1 and split ones drop below the
    # threshold, so a run grown to 20 000 fell to ~3 000 within 30 steps (measured) and the
    # medians were not of the count asked for.
    "callbacks.adc.prune_opacity=0",
]
STAGES = {  # key: label, in the order of a step
    "data": "data", "compose": "compose", "rasterize": "rasterize forward", "shade": "shade",
    "loss": "masking + losses", "raster_backward": "backward: rasterizer", "backward": "backward: the rest",
    "optimizer": "optimizer", "density_removal": "density control + removal", "logging": "logging",
    "lightning": "Lightning + rest",
}
# Stages timed apart even when called inside another stage: stage -> the outer stages it leaves.
SPLIT_FROM = {"raster_backward": ("backward",)}
RESULT_MARK = "TRAIN_STEP_RESULT "


class StageClock:
    """Exclusive wall time per stage: a stage's time excludes the stages it calls that are timed apart."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = defaultdict(float)
        self._stack: list[list[Any]] = []  # [name, start, seconds of the stages timed apart inside]

    def _timed_apart(self, name: str) -> bool:
        if not self._stack:
            return True
        return name == "logging" or self._stack[-1][0] in SPLIT_FROM.get(name, ())

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn`` timed as the stage ``name``."""
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if not self._timed_apart(name):
                return fn(*args, **kwargs)
            frame = [name, time.perf_counter(), 0.0]
            self._stack.append(frame)
            try:
                return fn(*args, **kwargs)
            finally:
                self._stack.pop()
                elapsed = time.perf_counter() - frame[1]
                self.totals[name] += elapsed - frame[2]
                if self._stack:
                    self._stack[-1][2] += elapsed
        return timed

    def take(self) -> dict[str, float]:
        """The seconds per stage since the last call."""
        out = dict(self.totals)
        self.totals.clear()
        return out


def _wrap_attribute(owner: Any, attribute: str, clock: StageClock, stage: str) -> None:
    """Replace ``owner.attribute`` (if it exists) by its timed version."""
    fn = getattr(owner, attribute, None)
    if fn is not None:
        setattr(owner, attribute, clock.wrap(stage, fn))


def _rasterizer_backward_owner() -> Optional[type]:
    """The autograd Function of the ``cpu`` backend whose backward is the rasterizer's (None if absent)."""
    try:
        from moomins.rasterizers.cpu import function
    except ImportError:
        return None
    return getattr(function, "CompositeFunction", None)


def make_recorder(clock: StageClock) -> Any:
    """A Lightning callback that times the optimizer and takes one sample of every stage per step."""
    import lightning as L

    class StepRecorder(L.Callback):
        def __init__(self) -> None:
            self.samples: list[dict[str, float]] = []
            self._last = 0.0

        def on_train_start(self, trainer: Any, system: Any) -> None:
            _wrap_attribute(system.optimizer_torch(), "step", clock, "optimizer")
            clock.take()
            self._last = time.perf_counter()

        def on_train_batch_end(self, trainer: Any, system: Any, *args: Any) -> None:
            now = time.perf_counter()
            sample = clock.take()
            sample["total"] = now - self._last
            sample["surfels"] = float(system.surfels.n)
            self.samples.append(sample)
            self._last = now

    return StepRecorder()


def instrument(system: Any, datamodule: Any, trainer: Any, callbacks: list[Any], clock: StageClock) -> None:
    """Time every stage of a training step (see the module docstring) on these objects."""
    for attribute, stage in (("compose", "compose"), ("rasterize", "rasterize"), ("loss", "loss"),
                             ("manual_backward", "backward"), ("after_update", "density_removal"),
                             ("log", "logging"), ("log_scalars", "logging")):
        _wrap_attribute(system, attribute, clock, stage)
    for method in ("forward", "shade_pixels"):
        _wrap_attribute(system.shader, method, clock, "shade")
    dataset_type = type(datamodule.dataset)
    dataset_type.__getitem__ = clock.wrap("data", dataset_type.__getitem__)
    owner = _rasterizer_backward_owner()
    if owner is not None:
        owner.backward = staticmethod(clock.wrap("raster_backward", owner.backward))
    for callback in callbacks:
        for hook in ("on_train_batch_start", "on_train_batch_end"):
            _wrap_attribute(callback, hook, clock, "logging")
    _wrap_attribute(getattr(trainer, "_logger_connector", None), "update_train_step_metrics", clock, "logging")


def grow_surfels(system: Any, count: int, seed: int) -> None:
    """Split surfels (density control's split, children in the surfel's plane) until there are ``count``."""
    import torch

    from moomins.models import optim_ops

    generator = torch.Generator().manual_seed(seed + 4242)
    while system.surfels.n < count:
        n = system.surfels.n
        mask = torch.zeros(n, dtype=torch.bool)
        mask[torch.randperm(n, generator=generator)[:min(n, count - n)]] = True
        optim_ops.split(system.surfels, None, mask, generator=generator)
    if system.density is not None:
        system.density_state = system.density.initialize_state(system.surfels.n)


def measure(scene: str, surfels: int, steps: int, warmup: int, seed: int) -> dict[str, Any]:
    """One worker's measurement (see the module docstring): per-step seconds of every stage."""
    import lightning as L
    from hydra import compose, initialize_config_dir

    import moomins.pipeline as pipeline
    from moomins.build import build_callbacks, build_datamodule, build_system
    from moomins.datamodules.readers import load_scene
    from moomins.registry import INITIALISERS
    from moomins.train import CONFIG_DIR

    overrides = [SCENES[scene], *STEADY_OVERRIDES, f"seed={seed}", f"callbacks.adc.max_surfels={surfels}"]
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    data = load_scene(cfg.data)
    L.seed_everything(seed, workers=True, verbose=False)
    init = INITIALISERS.get(str(cfg.init.name))(data, cfg.init, seed)
    system = build_system(cfg, data, init)
    grow_surfels(system, surfels, seed)
    datamodule = build_datamodule(cfg, data, system)
    with tempfile.TemporaryDirectory() as out_dir:
        callbacks = build_callbacks(cfg, data, Path(out_dir))
        clock = StageClock()
        recorder = make_recorder(clock)
        cfg.trainer.max_steps = warmup + steps  # the trainer's length; the schedule keeps the experiment's
        trainer = pipeline._trainer(cfg, Path(out_dir), [*callbacks, recorder])
        instrument(system, datamodule, trainer, callbacks, clock)
        started = time.perf_counter()
        trainer.fit(system, datamodule=datamodule)
        seconds = time.perf_counter() - started
    return {"samples": recorder.samples[warmup:], "fit_seconds": seconds, "scene": scene, "surfels": surfels}


def summarise(result: dict[str, Any]) -> dict[str, float]:
    """Median milliseconds per stage ("lightning": the step minus the stages) and of the whole step."""
    samples = result["samples"]
    timed = [key for key in STAGES if key != "lightning"]
    rest = [s["total"] - sum(s.get(k, 0.0) for k in timed) for s in samples]
    out = {key: 1e3 * statistics.median(s.get(key, 0.0) for s in samples) for key in timed}
    out["lightning"] = 1e3 * statistics.median(rest)
    out["total"] = 1e3 * statistics.median(s["total"] for s in samples)
    out["mean_total"] = 1e3 * statistics.fmean(s["total"] for s in samples)
    out["surfels_end"] = samples[-1]["surfels"]
    return out


def machine() -> str:
    """The CPU model, its cores and vector extensions, the torch version."""
    model = "unknown CPU"
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model == "unknown CPU":
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                flags = line
    except OSError:
        pass
    vector = "AVX-512" if "avx512f" in flags else ("AVX2" if "avx2" in flags else "no AVX2")
    import torch

    return (f"{model}, {os.cpu_count()} cores, {vector}, {platform.python_implementation()} "
            f"{platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads)")


def run_worker(checkout: Path, scene: str, surfels: int, args: argparse.Namespace) -> dict[str, Any]:
    """One measurement in a subprocess on ``checkout``; returns its summary and the load around it."""
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_WAIT_POLICY": "PASSIVE"}
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--scenes", scene,
               "--surfels", str(surfels), "--steps", str(args.steps), "--warmup", str(args.warmup),
               "--seed", str(args.seed)]
    load_before = os.getloadavg()[0]
    done = subprocess.run(command, cwd=checkout, env=env, capture_output=True, text=True)
    lines = [line for line in done.stdout.splitlines() if line.startswith(RESULT_MARK)]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"worker on {checkout} ({scene}, {surfels}) failed:\n{done.stderr[-4000:]}")
    result = json.loads(lines[-1][len(RESULT_MARK):])
    return {**summarise(result), "fit_seconds": result["fit_seconds"], "load": (load_before, os.getloadavg()[0])}


def whole_run(checkout: Path, steps: Optional[int]) -> dict[str, float]:
    """steps/s of ``python -m moomins.train +experiment=demo`` (mesh evaluation off) on ``checkout``."""
    with tempfile.TemporaryDirectory() as out_dir:
        command = [sys.executable, "-m", "moomins.train", "+experiment=demo", "callbacks.mesh_eval.enabled=false",
                   f"hydra.run.dir={out_dir}/run", "trainer.enable_progress_bar=false"]
        if steps is not None:
            command.append(f"trainer.max_steps={steps}")
        env = {**os.environ, "PYTHONPATH": str(checkout)}
        load_before = os.getloadavg()[0]
        done = subprocess.run(command, cwd=checkout, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"demo run on {checkout} failed:\n{done.stderr[-4000:]}")
        metrics = json.loads((Path(out_dir) / "run" / "metrics.json").read_text())
    seconds = float(metrics["timings"]["optimisation"])
    return {"steps": metrics["steps"], "seconds": seconds, "steps_per_s": metrics["steps"] / seconds,
            "surfels": metrics.get("surfels"), "mre": metrics["final"]["mre_deg"],
            "load": (load_before, os.getloadavg()[0])}


def _ratio(base: Optional[float], new: float) -> str:
    return "" if base is None or new <= 0 else f"{base / new:.2f}x"


def print_tables(results: dict[tuple[str, int], dict[str, dict[str, Any]]], baseline: bool) -> None:
    """Markdown: one summary table, then one stage table per scene and surfel count."""
    head = "| scene | surfels | " + ("baseline ms | " if baseline else "") + "this ms | " + \
           ("speed-up | " if baseline else "") + "load (before, after) |"
    print("\n" + head + "\n" + "|---" * (head.count("|") - 1) + "|")
    for (scene, surfels), by in results.items():
        base = by.get("baseline")
        new = by["this"]
        loads = ", ".join(f"{r['load'][0]:.1f}/{r['load'][1]:.1f}" for r in by.values())
        cells = [scene, str(surfels)] + ([f"{base['total']:.1f}"] if baseline else []) + [f"{new['total']:.1f}"]
        cells += [_ratio(base["total"], new["total"])] if baseline else []
        print("| " + " | ".join(cells + [loads]) + " |")
    for (scene, surfels), by in results.items():
        base = by.get("baseline")
        print(f"\n{scene}, {surfels} surfels (median ms per step; surfels at the end: "
              + ", ".join(f"{name} {r['surfels_end']:.0f}" for name, r in by.items()) + ")")
        print("| stage | " + ("baseline | " if baseline else "") + "this | " + ("ratio |" if baseline else ""))
        print("|---" * (4 if baseline else 2) + "|")
        for key, label in [*STAGES.items(), ("total", "**step**")]:
            cells = [label] + ([f"{base[key]:.1f}"] if baseline else []) + [f"{by['this'][key]:.1f}"]
            cells += [_ratio(base[key], by["this"][key])] if baseline else []
            print("| " + " | ".join(cells) + " |")


def parse_args(argv: Optional[list[str]] = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", default="demo,xyz_die", help=f"comma-separated, of {sorted(SCENES)}")
    parser.add_argument("--surfels", default="2000,20000", help="comma-separated canonical surfel counts")
    parser.add_argument("--steps", type=int, default=50, help="measured steps per worker (after the warm-up)")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--baseline", type=Path, default=None, help="a checkout of the base commit")
    parser.add_argument("--rounds", type=int, default=1, help="alternations of baseline and this checkout")
    parser.add_argument("--whole-run", action="store_true", help="also steps/s of a whole default demo run")
    parser.add_argument("--whole-run-steps", type=int, default=None, help="its trainer.max_steps (default: the demo's)")
    parser.add_argument("--json", type=Path, default=None, help="write every summary here")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main() -> None:
    args = parse_args()
    if args.worker:
        result = measure(args.scenes, int(args.surfels), args.steps, args.warmup, args.seed)
        print(RESULT_MARK + json.dumps(result), flush=True)
        return
    this = Path(__file__).resolve().parents[1]
    checkouts = {"this": this} if args.baseline is None else {"baseline": args.baseline.resolve(), "this": this}
    print(f"machine: {machine()}")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    results: dict[tuple[str, int], dict[str, dict[str, Any]]] = {}
    for scene in args.scenes.split(","):
        for surfels in map(int, args.surfels.split(",")):
            rounds: dict[str, list[dict[str, Any]]] = defaultdict(list)
            for _ in range(args.rounds):
                for name, checkout in checkouts.items():
                    rounds[name].append(run_worker(checkout, scene, surfels, args))
                    print(f"  {scene} {surfels} {name}: {rounds[name][-1]['total']:.1f} ms", flush=True)
            results[(scene, surfels)] = {name: min(runs, key=lambda r: r["total"]) for name, runs in rounds.items()}
    print_tables(results, args.baseline is not None)
    runs = {}
    if args.whole_run:
        print("\nwhole demo run (+experiment=demo, mesh evaluation off): steps/s of the optimisation")
        for name, checkout in checkouts.items():
            runs[name] = whole_run(checkout, args.whole_run_steps)
            r = runs[name]
            print(f"  {name}: {r['steps']} steps in {r['seconds']:.1f} s = {r['steps_per_s']:.2f} steps/s, "
                  f"{r['surfels']} surfels at the end, final MRE {r['mre']}, load {r['load'][0]:.1f}/{r['load'][1]:.1f}")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json is not None:
        args.json.write_text(json.dumps({"machine": machine(), "steps": {f"{s}@{n}": v for (s, n), v in
                                                                          results.items()}, "whole_run": runs}))


if __name__ == "__main__":
    main()
