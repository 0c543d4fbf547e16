"""What training hands the model: delta actions, blind policies, state dropout and noise, the image
read-out and early weighting."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from chorus.data.synthetic import write_synthetic_team
from chorus.errors import ChorusError
from chorus.training import checkpoints as ck
from chorus.training.config import TrainConfig
from chorus.training.presets import get_preset
from chorus.training.trainer import train
from tests.helpers import debug, run


def test_delta_action_policy_serves_absolute_targets(tmp_path: Path) -> None:
    """Trained with delta ee/base actions, a checkpoint answers with state + offset, in absolute units."""
    from chorus.policy import Policy

    data = dataclasses.replace(get_preset("debug").data, delta_groups=("base", "ee_pos"))
    res = train(debug(tmp_path, num_steps=1, data=data), show_progress=False)
    policy = Policy.load(res.checkpoint)
    assert policy.meta.delta_groups == ("base", "ee_pos")
    spec = policy.robots["kinova"].spec
    obs = {"images": {c.name: np.zeros((c.height, c.width, 3), np.uint8) for c in spec.cameras}}
    noise = torch.zeros(1, policy.horizon, 32)
    ee = [i for i, d in enumerate(spec.action) if d.group == "ee_pos"]
    s0 = np.zeros(spec.state_dim, np.float32)
    s1 = s0.copy()
    s1[ee] += 0.05  # the arm has moved 5 cm; nothing else changed
    a0 = policy.infer("kinova", {**obs, "state": s0}, noise=noise)
    a1 = policy.infer("kinova", {**obs, "state": s1}, noise=noise)
    # the state also enters the model, so the offsets may change a little; the targets follow the arm
    assert np.abs((a1[:, ee] - a0[:, ee]).mean() - 0.05) < 0.02
    with pytest.raises(ChorusError, match="not dim groups"):
        train(debug(tmp_path, "bad", data=dataclasses.replace(data, delta_groups=("elbow",))), show_progress=False)
    with pytest.raises(ChorusError, match="not registered"):  # a typo would silently leave the group absolute
        train(
            debug(tmp_path, "bad", data=dataclasses.replace(data, delta_groups=("yam/mobil:base",))),
            show_progress=False,
        )


def _obs(spec, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras}
    return {"images": images, "state": np.zeros(spec.state_dim, np.float32)}


def test_a_blind_policy_is_trained_and_served_without_pixels(tmp_path: Path) -> None:
    """data.blind: the checkpoint says so and the served policy answers the same whatever its cameras show,
    while a policy trained with cameras does not."""
    from chorus.policy import Policy, Query

    seeing = Policy.load(train(debug(tmp_path, "seeing", num_steps=2), show_progress=False).checkpoint)
    data = dataclasses.replace(get_preset("debug").data, blind=True)
    ckpt = train(debug(tmp_path, "blind", num_steps=2, data=data), show_progress=False).checkpoint
    assert ck.read_meta(ckpt)[0].blind and not seeing.meta.blind
    blind = Policy.load(ckpt)
    noise = torch.randn(1, blind.model.config.action_horizon, 32, generator=torch.Generator().manual_seed(0))
    for pol, same in ((blind, True), (seeing, False)):
        robot = next(iter(pol.robots))
        spec = pol.robots[robot].spec
        item = pol.prepare(Query(robot, _obs(spec, 1)))
        assert (not any(bool(m) for m in item["image_masks"].values())) == same
        a, b = (pol.infer(robot, _obs(spec, s), noise=noise) for s in (1, 2))
        assert np.array_equal(a, b) == same


def _given_to_model(cfg: TrainConfig, batch: dict, step: int) -> dict:
    """The batch ``_micro_inputs`` hands the model at ``step`` (the whole batch as one micro-batch)."""
    from chorus.models.config import get_model_config
    from chorus.models.inputs import ModelInputs
    from chorus.training.trainer import _micro_inputs

    seen = {}

    class Spy(ModelInputs):
        def __call__(self, b):  # what the model would be given
            seen.update(b)
            raise StopIteration

    n = len(batch["state_dim_mask"])
    with pytest.raises(StopIteration):
        _micro_inputs(batch, Spy(get_model_config("pi05_dummy")), cfg, step, 0, n, torch.device("cpu"))
    return seen


def test_state_dropout_leaves_the_state_out_of_a_share_of_prompts(tmp_path: Path) -> None:
    from chorus.training.config import check_config

    def masks(p: float, step: int) -> torch.Tensor:
        cfg = debug(tmp_path, data=dataclasses.replace(get_preset("debug").data, state_dropout=p), batch_size=400)
        batch = {"state_dim_mask": torch.ones(400, 32, dtype=torch.bool), "images": {}}
        return _given_to_model(cfg, batch, step)["state_dim_mask"]

    assert masks(0.0, 3).all()
    dropped = ~masks(0.3, 3).any(dim=1)  # (400,) whole prompts lose their state, never some dims
    assert 80 < int(dropped.sum()) < 160 and (masks(0.3, 3).all(dim=1) | dropped).all()
    assert torch.equal(dropped, ~masks(0.3, 3).any(dim=1))  # the same step draws the same
    assert not torch.equal(dropped, ~masks(0.3, 4).any(dim=1))
    with pytest.raises(ChorusError, match="state-dropout"):
        check_config(debug(tmp_path, data=dataclasses.replace(get_preset("debug").data, state_dropout=1.0)))


def test_state_noise_jitters_the_real_state_dims_the_model_is_given(tmp_path: Path) -> None:
    from chorus.training.config import check_config

    real = torch.arange(32).expand(400, 32) < 11  # (400, 32): an 11-dim robot, padded to 32
    state = torch.where(real, torch.linspace(-0.9, 0.9, 32).expand(400, 32), torch.zeros(400, 32))

    def given(sigma: float, step: int, dropout: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        data = dataclasses.replace(get_preset("debug").data, state_noise=sigma, state_dropout=dropout)
        cfg = debug(tmp_path, data=data, batch_size=400)
        seen = _given_to_model(cfg, {"state": state.clone(), "state_dim_mask": real.clone(), "images": {}}, step)
        return seen["state"], seen["state_dim_mask"]

    assert torch.equal(given(0.0, 3)[0], state)
    jitter = given(0.05, 3)[0] - state  # (400, 32)
    assert abs(float(jitter[real].std()) - 0.05) < 0.005 and abs(float(jitter[real].mean())) < 0.005
    assert torch.equal(jitter[~real], torch.zeros_like(jitter[~real]))  # padding stays zero
    assert torch.equal(given(0.05, 3)[0], state + jitter)  # the same step draws the same
    assert not torch.equal(given(0.05, 4)[0], state + jitter)
    noisy, mask = given(0.05, 3, dropout=0.3)  # a dropped state gets no noise where it is hidden anyway
    assert torch.equal(noisy[~mask], state[~mask]) and not mask.all(dim=1).all()
    with pytest.raises(ChorusError, match="state-noise"):
        check_config(debug(tmp_path, data=dataclasses.replace(get_preset("debug").data, state_noise=-0.1)))


# ------------------------------------------------------------------------------------- image read-out
def test_look_weight_trains_on_collected_look_targets_and_needs_them(tmp_path: Path, capsys) -> None:
    from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
    from chorus.data.team import TeamDataset
    from chorus.sim.collect import collect

    code, _, err = run(capsys, "train", "debug", "--exp-name", "x", "--runs-dir", tmp_path / "runs",
                       "--num-steps", "1", "--look-weight", "0.1")  # fmt: skip
    assert code == 2 and "observation.environment_state" in err and "Traceback" not in err  # synthetic data has none
    code, _, err = run(
        capsys, "train", "debug", "--exp-name", "x", "--runs-dir", tmp_path / "runs", "--look-weight", "-1"
    )
    assert code == 2 and "--look-weight must be >= 0" in err

    collect("basket_lift", 2, tmp_path / "team", image_hw=(32, 32))
    save_stats(tmp_path / "team" / NORM_STATS_NAME, compute_team_stats(TeamDataset(tmp_path / "team")))
    code, _, err = run(capsys, "train", "debug", "--exp-name", "look", "--runs-dir", tmp_path / "runs",
                       "--data.path", tmp_path / "team", "--data.no-synthetic", "--num-steps", "3",
                       "--log-every", "1", "--look-weight", "0.5")  # fmt: skip
    assert code == 0, err
    rows = [json.loads(x) for x in (tmp_path / "runs/debug/look/metrics.jsonl").read_text().splitlines()]
    looks = [x["train/look_loss"] for x in rows if "train/look_loss" in x]
    assert len(looks) == 3 and all(np.isfinite(looks)) and all(v > 0 for v in looks)
    cfg = json.loads((ck.resolve_checkpoint(tmp_path / "runs/debug/look") / "train_config.json").read_text())
    assert cfg["look_weight"] == 0.5


def test_early_weight_draws_a_runs_early_tuples_more_often(tmp_path: Path) -> None:
    from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
    from chorus.data.team import TeamDataset
    from chorus.training.config import check_config
    from chorus.training.data import build_data

    root = write_synthetic_team(tmp_path / "team", episodes=4, seconds=2.0)
    save_stats(root / NORM_STATS_NAME, compute_team_stats(TeamDataset(root)))

    def early_share(**data) -> float:
        data = dataclasses.replace(get_preset("debug").data, synthetic=False, path=str(root), **data)
        cfg = debug(tmp_path, data=data)
        built = build_data(cfg, root, horizon=4)
        idx = built.sampler.draw(20000)
        return float((built.train.start_times()[idx] < 0.5).mean())

    plain = early_share()
    assert plain == pytest.approx(0.25, abs=0.02)  # 0.5 s of every 2 s episode
    assert early_share(early_weight=3.0, early_s=0.5) == pytest.approx(0.5, abs=0.02)  # 3 x 1 / (3 x 1 + 3)
    assert early_share(early_weight=3.0, early_s=1.0) != pytest.approx(0.5, abs=0.02)  # the window is the flag's
    for bad, msg in (({"early_weight": 0.0}, "early-weight"), ({"early_s": 0.0}, "early-s")):
        with pytest.raises(ChorusError, match=msg):
            check_config(debug(tmp_path, data=dataclasses.replace(get_preset("debug").data, **bad)))
