"""End to end, a policy must act on what its camera shows: a task whose actions depend only on the image.

The robot's state and prompt are the same in every episode; only where a red square sits in its top
camera (left or right half) says which way to move. A model trained through ``chorus.training`` and
queried through ``Policy.infer`` must move left for a square on the left and right for one on the right,
on square positions it never saw. If images were dropped, misrouted to another slot, masked out, or
scrambled between training and serving, it could only predict the average (no motion).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from chorus.cli import main
from chorus.data.synthetic import SQUARE_SHIFT as SHIFT
from chorus.data.synthetic import SQUARE_SIZE as SIZE
from chorus.data.synthetic import SQUARE_STATE as STATE
from chorus.data.synthetic import square_observation as observation
from chorus.data.synthetic import write_square_team
from chorus.policy import Policy
from chorus.training import train
from chorus.training.config import DataConfig, OptimConfig, TrainConfig
from chorus.training.presets import get_preset


def probe_config(team: Path, runs: Path, name: str = "squares", seed: int = 0, **data: object) -> TrainConfig:
    """The debug preset, 200 steps at lr 1e-3 on the square team."""
    return get_preset("debug").replace(
        exp_name=name,
        runs_dir=str(runs),
        seed=seed,
        data=DataConfig(
            path=str(team), image_hw=(SIZE, SIZE), num_workers=0, val_fraction=0.0, augment_shift=2, **data
        ),
        optim=OptimConfig(peak_lr=1e-3, warmup_steps=10, decay_steps=200, decay_lr=1e-4),
        batch_size=16,
        noise_draws=4,
        num_steps=200,
        save_every=200,
        val_every=0,
        log_every=50,
    )


def moves(policy: Policy, seed: int = 123) -> tuple[np.ndarray, np.ndarray]:
    """Mean x motion of the policy's chunks for 4 unseen squares on the left and 4 on the right."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(0)
    moved: dict[int, list[float]] = {-1: [], 1: []}
    for side in (-1, 1):
        for _ in range(4):
            chunk = policy.infer("arx", observation(side, rng))  # (H, 7) in metres
            moved[side].append(float(chunk[:, 0].mean() - STATE[0]))
    return np.array(moved[-1]), np.array(moved[1])


@pytest.mark.slow
def test_a_trained_policy_acts_on_what_its_camera_shows(tmp_path: Path) -> None:
    team = write_square_team(tmp_path / "team")
    assert main(["data", "stats", str(team)]) == 0
    policy = Policy.load(train(probe_config(team, tmp_path / "runs"), show_progress=False).checkpoint)
    left, right = moves(policy)
    assert (left < -SHIFT / 2).all() and (right > SHIFT / 2).all(), (left, right)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # two trainings: ~100 s on a quiet 2-core machine
def test_a_normalisation_floor_takes_sensor_jitter_out_of_the_loss(tmp_path: Path) -> None:
    # 1 mm (std) of jitter on z and the rotations, dims that should be constant: quantile normalisation
    # blows it up to unit size and the loss is spent fitting noise, unless min_spread treats them as constant.
    team = write_square_team(tmp_path / "team", jitter=1e-3)
    assert main(["data", "stats", str(team)]) == 0
    final_loss = {}
    for floor in (1e-4, 3e-3):
        res = train(probe_config(team, tmp_path / "runs", f"floor{floor}", min_spread=floor), show_progress=False)
        rows = [json.loads(x) for x in (res.run / "metrics.jsonl").read_text().splitlines()]
        final_loss[floor] = np.mean([r["train/loss"] for r in rows if "train/loss" in r][-2:])
        left, right = moves(Policy.load(res.checkpoint))
        assert (left < -SHIFT / 2).all() and (right > SHIFT / 2).all(), (floor, left, right)
    assert final_loss[3e-3] < final_loss[1e-4] / 5, final_loss  # measured 0.013 vs 0.375
