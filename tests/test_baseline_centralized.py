"""The centralized baseline: the team resampled into one robot, trained and served like CHORUS, deployed
by a runtime that gathers every robot's observation for each query."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chorus.baselines.centralized import TEAM_ROBOT, write_centralized_team
from chorus.data.centralized import CentralizedConfig, CentralizedTeamDataset
from chorus.data.stats import compute_team_stats
from chorus.data.team import TeamDataset


@pytest.mark.parametrize(("rate", "hz"), [("downsample", 15), ("upsample", 30)])
def test_the_team_becomes_one_robot_at_the_shared_rate(toy_team: Path, tmp_path: Path, rate: str, hz: int) -> None:
    src = TeamDataset(toy_team)
    out = write_centralized_team(toy_team, tmp_path / f"central-{rate}", rate=rate)
    team = TeamDataset(out)
    assert [r.name for r in team.robots] == [TEAM_ROBOT] and team.num_episodes == src.num_episodes
    robot = team.robots[0]
    spec = robot.spec
    assert spec.control_hz == hz and robot.fps == hz
    assert spec.action_names[:3] == [f"kinova.{n}" for n in src.robot("kinova").spec.action_names[:3]]
    assert spec.action_dim == sum(r.spec.action_dim for r in src.robots)
    assert sorted(spec.camera_names) == sorted(f"{r.name}_{c}" for r in src.robots for c in r.spec.camera_names)
    view = CentralizedTeamDataset(src, compute_team_stats(src), CentralizedConfig(rate=rate, horizon=1))
    ep = robot.dataset.episode(0)
    for k in (0, 7):
        raw = view.raw_tick(0, k)
        assert np.allclose(ep.action[k], raw["actions"][0], atol=1e-6)  # the joint action of tick k
        assert np.allclose(ep.state[k], np.concatenate([raw["state"][r.name] for r in src.robots]), atol=1e-6)
    assert "kinova" in robot.prompt and "yam" in robot.prompt  # the prompt names every member


@pytest.mark.timeout(1200)
def test_centralized_policy_runs_the_whole_team_from_one_client(tmp_path: Path) -> None:
    """Handover: Kinova 15 Hz, YAM 30 Hz. Upsampled to 30 Hz, one client gathers both robots' views."""
    from chorus.checkpoint import read_meta
    from chorus.eval.harness import Cell, HarnessSettings, ensure_models, evaluate_cell
    from chorus.eval.methods import Budget
    from chorus.eval.protocol import Variant, get_experiment
    from chorus.runtime.settings import EvalSettings

    s = HarnessSettings(tmp_path / "reports", tmp_path / "work", budget=Budget(steps=2), demos=2)
    models = ensure_models(s, "handover", "centralized_up", 0)
    assert list(models["robots"]) == [TEAM_ROBOT]
    meta, _ = read_meta(Path(models["robots"][TEAM_ROBOT]) / "checkpoints" / "2")
    assert meta.robots[0].spec.control_hz == 30 and len(meta.slots) == 4  # both robots' top + wrist cameras
    cell = Cell("handover", "centralized_up", 0, Variant("standard"))
    cell = evaluate_cell(s, EvalSettings(episodes=1), get_experiment("q3"), cell, models)
    r = cell["episodes"][0]["robots"]
    assert list(r) == [TEAM_ROBOT] and r[TEAM_ROBOT]["requests"] > 0 and r[TEAM_ROBOT]["errors"] == 0


def test_the_joined_team_carries_every_members_look_target(tmp_path: Path, capsys) -> None:
    """Where every robot records its look target, the joined frames carry all of them (each member's latest
    at or before the tick), a centralized copy written before that is written again, and the read-out
    trains on the joined targets."""
    import json

    from chorus.baselines.centralized import centralized_data
    from chorus.cli import main
    from chorus.data.stats import NORM_STATS_NAME, save_stats
    from chorus.data.synthetic import write_synthetic_team

    looks = write_synthetic_team(tmp_path / "looks", episodes=3, seconds=1.0, image_size=16, look_targets=True)
    plain = write_synthetic_team(tmp_path / "plain", episodes=3, seconds=1.0, image_size=16)
    for root in (looks, plain):
        save_stats(root / NORM_STATS_NAME, compute_team_stats(TeamDataset(root)))
    old = looks.parent / f"{looks.name}-centralized-downsample"
    write_centralized_team(plain, old)  # as written before the look targets were joined
    assert TeamDataset(old).robots[0].dataset.env_state_names == []

    out = centralized_data(looks, "downsample")
    assert out == old
    src, team = TeamDataset(looks), TeamDataset(out)
    names = team.robots[0].dataset.env_state_names
    assert names == [f"{r.name}.target_{a}" for r in src.robots for a in "xyz"]
    view = CentralizedTeamDataset(src, compute_team_stats(src), CentralizedConfig(horizon=1))
    for e in range(src.num_episodes):
        joined = team.robots[0].dataset.episode(e).env_state
        members = np.concatenate([src.robot(r.name).dataset.episode(e).env_state[0] for r in src.robots])
        assert np.allclose(joined[0], members, atol=1e-6)  # the targets are constant within an episode
        assert not np.allclose(joined[0, :3], joined[0, 3:])  # and each member's is its own
        for k in (0, len(joined) - 1):
            assert np.allclose(joined[k], np.concatenate(list(view.raw_tick(e, k)["env_state"].values())), atol=1e-6)
    assert centralized_data(looks, "downsample") == out  # now reused as it is
    assert TeamDataset(write_centralized_team(plain, tmp_path / "c")).robots[0].dataset.env_state_names == []

    args = ["--data.path", str(out), "--data.no-synthetic", "--num-steps", "2", "--log-every", "1"]
    code = main(["train", "debug", "--exp-name", "central", "--runs-dir", str(tmp_path / "runs"), *args,
                 "--look-weight", "0.5"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    rows = [json.loads(x) for x in (tmp_path / "runs/debug/central/metrics.jsonl").read_text().splitlines()]
    assert [np.isfinite(x["train/look_loss"]) for x in rows if "train/look_loss" in x] == [True, True]
