"""End to end, a policy must act on what its camera shows: a task whose actions depend only on the image.

The robot's state and prompt are the same in every episode; only where a red square sits in its top
camera (left or right half) says which way to move. A model trained through ``chorus.training`` and
queried through ``Policy.infer`` must move left for a square on the left and right for one on the right,
on square positions it never saw. If images were dropped, misrouted to another slot, masked out, or
scrambled between training and serving, it could only predict the average (no motion).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from chorus.cli import main
from chorus.data.synthetic import small_camera_spec
from chorus.data.team import TeamWriter
from chorus.policy import Policy
from chorus.training import train
from chorus.training.config import DataConfig, OptimConfig
from chorus.training.presets import get_preset

SIZE = 32
STATE = np.array([0.3, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0], np.float32)  # ARX arm: ee xyz, rpy, gripper
SHIFT = 0.1  # m the target moves to the square's side


def square_image(side: int, rng: np.random.Generator) -> np.ndarray:
    """A grey (SIZE, SIZE, 3) view with a red 12 px square in the left (side -1) or right (+1) half."""
    img = np.full((SIZE, SIZE, 3), 128, np.uint8)
    x = int(rng.integers(0, 4)) if side < 0 else int(rng.integers(SIZE // 2, SIZE - 12))
    y = int(rng.integers(0, SIZE - 12))
    img[y : y + 12, x : x + 12] = (220, 30, 30)
    return img


def observation(side: int, rng: np.random.Generator) -> dict:
    # The wrist camera shows nothing useful: only the top camera carries the cue.
    blank = np.full((SIZE, SIZE, 3), 90, np.uint8)
    return {"state": STATE.copy(), "images": {"top": square_image(side, rng), "wrist": blank}}


def write_square_team(root: Path, episodes: int = 12, seed: int = 0) -> Path:
    # State and the unused action dims are exactly constant. With 1 mm of per-frame jitter on them, quantile
    # normalisation scales the jitter to unit size and 200 steps no longer suffice (docs/experiments.md).
    rng = np.random.default_rng(seed)
    spec = small_camera_spec("arx/arm", SIZE)
    writer = TeamWriter.create(root, team="probe", task="move to the square", robots=[("arx", spec, "you move")])
    for e in range(episodes):
        side = -1 if e % 2 == 0 else 1
        obs = observation(side, rng)
        ep = writer.start_episode()
        for _ in range(15):
            action = STATE.copy()
            action[:2] += SHIFT * side
            action[6] = 1.0 if side > 0 else 0.0
            ep["arx"].add_frame(state=STATE, action=action, images=obs["images"])
        writer.save_episode(ep, start_time={"arx": 0.0})
    writer.finalize()
    return root


@pytest.mark.slow
def test_a_trained_policy_acts_on_what_its_camera_shows(tmp_path: Path) -> None:
    team = write_square_team(tmp_path / "team")
    assert main(["data", "stats", str(team)]) == 0
    cfg = get_preset("debug").replace(
        exp_name="squares",
        runs_dir=str(tmp_path / "runs"),
        data=DataConfig(path=str(team), image_hw=(SIZE, SIZE), num_workers=0, val_fraction=0.0, augment_shift=2),
        optim=OptimConfig(peak_lr=1e-3, warmup_steps=10, decay_steps=200, decay_lr=1e-4),
        batch_size=16,
        noise_draws=4,
        num_steps=200,
        save_every=200,
        val_every=0,
        log_every=50,
    )
    policy = Policy.load(train(cfg, show_progress=False).checkpoint)
    rng = np.random.default_rng(123)  # square positions unseen in training
    torch.manual_seed(0)
    moved = {side: [] for side in (-1, 1)}
    for side in (-1, 1):
        for _ in range(4):
            chunk = policy.infer("arx", observation(side, rng))  # (H, 7) in metres
            moved[side].append(float(chunk[:, 0].mean() - STATE[0]))
    left, right = np.array(moved[-1]), np.array(moved[1])
    assert (left < -SHIFT / 2).all() and (right > SHIFT / 2).all(), (left, right)
