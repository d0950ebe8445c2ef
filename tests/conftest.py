"""Suite-wide test settings: two CPU threads (the CI machine) and deterministic seeds."""

import os

# As the entry point does (moomins/train.py): OpenMP threads that spin while waiting steal the
# cores other processes need; must be set before torch loads its OpenMP runtime.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def tiny_die_scene_dir(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """A 160x120 synthetic die scene with 4 instances, rendered once per test session."""
    from moomins.synth import generate_scene

    out = tmp_path_factory.mktemp("tiny_die") / "scene"
    return generate_scene("die", instances=4, width=160, height=120, seed=3, out=out,
                          distance=350.0, spp=4, variant="scalar_rgb")


def compose_config(overrides: list[str]):  # noqa: ANN201
    """The real Hydra composition of conf/train.yaml with command-line style overrides."""
    from hydra import compose, initialize_config_dir

    from moomins.train import CONFIG_DIR

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=overrides)
