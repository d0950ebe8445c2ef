"""Benchmark of the pose recovery (moomins.strategy.recovery) on the object of a finished run.

The run's canonical object and poses are restored from its ``checkpoints/last.ckpt`` (any run of
``python -m moomins.train``, e.g. ``make demo``). ``--count`` instances, drawn with ``--seed``, are
turned by ``--degrees`` (random axes) and searched one by one at the run's config (the grid of
``callbacks.pose_recovery``, overridable with Hydra-style ``--set key=value``); the table gives,
per instance, the rotation error against the run's own pose before and after, whether the search
replaced the pose, its renders and seconds. The run's pose, not the GT, is the reference: the
search can only find what the fitted object explains.

    python benchmarks/recovery.py --run DIR [--count 8] [--degrees 120] [--seed 0]
                                  [--set callbacks.pose_recovery.views=24 ...]

Not part of the tests; the seconds are this machine's (2 shared cores: compare, do not quote
alone).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the CLI: spinning threads slow small renders ~15x

import torch  # noqa: E402
import yaml  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from moomins.build import build_system  # noqa: E402
from moomins.configs.callbacks import RecoveryConfig  # noqa: E402
from moomins.configs.store import to_schema  # noqa: E402
from moomins.datamodules.readers import load_scene  # noqa: E402
from moomins.geometry import matrix_to_rotation_6d, random_rotations_exact_angle, rotation_angle_deg  # noqa: E402
from moomins.registry import INITIALISERS  # noqa: E402
from moomins.strategy.recovery import PoseRecovery  # noqa: E402


def restore(run: Path, overrides: list[str]):  # noqa: ANN201
    """The system of the finished run ``run`` at its last checkpoint, and its scene."""
    cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
    for item in overrides:
        key, value = item.split("=", 1)
        OmegaConf.update(cfg, key, yaml.safe_load(value), force_add=False)
    scene = load_scene(cfg.data)
    system = build_system(cfg, scene, INITIALISERS.get(str(cfg.init.name))(scene, cfg.init, int(cfg.seed)))
    checkpoint = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    system.load_state_dict(checkpoint["state_dict"])
    system.on_load_checkpoint(checkpoint)
    # a run made before the recovery existed has no such key: the defaults
    recovery_cfg = to_schema(cfg.callbacks.get("pose_recovery"), RecoveryConfig, "callbacks.pose_recovery")
    system.recovery = PoseRecovery(recovery_cfg, scene.image, scene.visible_masks, scene.K)
    optimizer = torch.optim.Adam(system.parameter_groups())
    system.optimizer_torch = lambda: optimizer  # reset_pose zeroes the pose moments of this optimizer
    return system, scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a finished run folder (with checkpoints/last.ckpt)")
    parser.add_argument("--count", type=int, default=8)
    parser.add_argument("--degrees", type=float, default=120.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], help="a config override key=value")
    args = parser.parse_args()
    if not (args.run / "checkpoints" / "last.ckpt").is_file():
        sys.exit(f"error: {args.run}/checkpoints/last.ckpt does not exist: give the folder of a finished run")
    system, scene = restore(args.run, args.set)
    generator = torch.Generator().manual_seed(args.seed)
    active = torch.nonzero(system.poses.active).squeeze(1)
    chosen = active[torch.randperm(len(active), generator=generator)[: args.count]].tolist()
    turns = random_rotations_exact_angle(len(chosen), args.degrees, generator=generator).float()
    R_run = system.poses.matrices()[0].detach().clone()
    print(f"run {args.run} ({scene.width}x{scene.height}, {system.surfels.n} surfels, {system.poses.J} instances); "
          f"{platform.processor() or platform.machine()}, torch {torch.get_num_threads()} threads\n")
    print("| instance | error before ° | error after ° | replaced | renders | seconds |")
    print("|---|---|---|---|---|---|")
    seconds, errors = [], []
    for j, turn in zip(chosen, turns):
        with torch.no_grad():
            system.poses.rot6d[j] = matrix_to_rotation_6d(turn @ R_run[j])
        before = float(rotation_angle_deg((system.poses.matrices()[0][j].detach().T @ R_run[j])[None]))
        R, t = system.poses.matrices()
        result = system.recovery.search(system.render_object, j, R[j].detach(), t[j].detach())
        after = float(rotation_angle_deg((result.R.T @ R_run[j])[None]))
        with torch.no_grad():
            system.poses.rot6d[j] = matrix_to_rotation_6d(R_run[j])  # the next instance sees the run's scene
        seconds.append(result.seconds)
        errors.append(after)
        print(f"| {j} | {before:.1f} | {after:.2f} | {'yes' if result.accepted else 'no'} | {result.renders} | "
              f"{result.seconds:.2f} |")
    within = sum(e < 5.0 for e in errors)
    print(f"\nwithin 5° after: {within}/{len(errors)}; median {statistics.median(errors):.2f}°; "
          f"seconds per instance: median {statistics.median(seconds):.2f}, max {max(seconds):.2f}")


if __name__ == "__main__":
    main()
