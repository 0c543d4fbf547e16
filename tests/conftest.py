"""Small team datasets written by the tests themselves."""

from __future__ import annotations

import os

# Offscreen rendering for the simulator tests, whichever module imports MuJoCo first.
os.environ.setdefault("MUJOCO_GL", "egl")

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from chorus.data.synthetic import small_camera_spec, write_synthetic_team
from chorus.data.team import TeamWriter
from chorus.embodiments import EmbodimentSpec

#: Pure colours per robot position, far apart even after lossy video coding.
SIGNATURE_COLORS = ((255, 0, 0), (0, 0, 255), (0, 255, 0))


def write_signature_team(
    root: Path,
    robots: list[tuple[str, EmbodimentSpec, str]],
    lengths: list[dict[str, int]],
    *,
    start_times: list[dict[str, float]] | None = None,
    salt: dict[str, float] | None = None,
) -> Path:
    """A team whose every value says which robot it belongs to.

    Robot i's state is ``1000 (i + 1) + frame + salt[name]``, its action ``-(1000 (i + 1) + frame + salt)``
    in every dim, and its camera frames are filled with SIGNATURE_COLORS[i].
    """
    w = TeamWriter.create(root, team="sig", task="prove isolation", robots=robots)
    for e, lens in enumerate(lengths):
        ep = w.start_episode()
        for i, (name, spec, _) in enumerate(robots):
            for k in range(lens[name]):
                v = 1000.0 * (i + 1) + k + (salt or {}).get(name, 0.0)
                images = {c.name: np.full((c.height, c.width, 3), SIGNATURE_COLORS[i], np.uint8) for c in spec.cameras}
                ep[name].add_frame(state=np.full(spec.state_dim, v), action=np.full(spec.action_dim, -v), images=images)
        w.save_episode(ep, start_time=None if start_times is None else start_times[e])
    return root


@pytest.fixture(scope="session")
def toy_team_master(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_team(tmp_path_factory.mktemp("toy") / "team", episodes=3, seconds=1.0, image_size=16)


@pytest.fixture
def toy_team(toy_team_master: Path, tmp_path: Path) -> Path:
    """A fresh copy of a 3-episode toy team (Kinova 15 Hz + YAM 30 Hz, 16 px cameras) that a test may damage."""
    dst = tmp_path / "team"
    shutil.copytree(toy_team_master, dst)
    return dst


@pytest.fixture
def spec16() -> Callable[[str], EmbodimentSpec]:
    return lambda key: small_camera_spec(key, 16)


def randomize_(model, seed: int = 0, std: float = 0.1):
    """Every parameter random, the zero-initialised adaRMS layers and norm scales included: a fresh π0.5
    has all-zero gates on the expert, which would hide any bug in how the expert sees the prefix."""
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return model


@pytest.fixture
def dummy_model():
    from chorus.models import Pi05Model, get_model_config

    return randomize_(Pi05Model(get_model_config("pi05_dummy"))).eval()


@pytest.fixture(scope="module")
def checkpoint_sim(tmp_path_factory) -> Path:
    """A tiny checkpoint trained on two simulated basket-lift demos (32 px)."""
    from chorus.cli import main
    from chorus.sim.collect import collect

    root = tmp_path_factory.mktemp("simckpt")
    team = root / "team"
    collect("basket_lift", 2, team, image_hw=(32, 32))
    assert main(["data", "stats", str(team)]) == 0
    args = ["train", "debug", "--exp-name", "r", "--runs-dir", root / "runs", "--data.no-synthetic",
            "--data.path", team, "--num-steps", "2"]  # fmt: skip
    assert main([str(a) for a in args]) == 0
    return root / "runs/debug/r"
