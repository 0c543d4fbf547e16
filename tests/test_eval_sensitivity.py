"""`chorus eval sensitivity`: how far each state dim, moved by a few prompt bins, moves a policy's plan."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from chorus.cli import main
from chorus.errors import ChorusError
from chorus.eval.sensitivity import BIN, state_sensitivity
from chorus.policy import Policy


@pytest.fixture(scope="module")
def policy(checkpoint_sim: Path) -> Policy:
    return Policy.load(checkpoint_sim)


def constructed(policy: Policy, robot: str, monkeypatch) -> tuple[int, int, int]:
    """Make ``policy`` plan ee_x from state dim 0 alone (gain 10) and move ee_y by 0.001 when every camera is
    blanked (normalised units): the answer is known. Returns (state dim, ee_x, ee_y) indices."""
    names = list(policy.robots[robot].spec.action_names)
    ex, ey = names.index("ee_x"), names.index("ee_y")

    def sample(items, noise=None):
        out = np.zeros((len(items), policy.horizon, 32), np.float32)
        for i, it in enumerate(items):
            out[i, :, ex] = 10.0 * float(it["state"][0])
            if not any(v.any() for v in it["images"].values()):
                out[i, :, ey] += 0.001
        return out

    monkeypatch.setattr(policy, "sample", sample)
    return 0, ex, ey


def test_the_dim_the_plan_hangs_on_comes_first_with_its_move(policy: Policy, checkpoint_sim: Path, monkeypatch) -> None:
    robot = "kinova"
    d, ex, ey = constructed(policy, robot, monkeypatch)
    rep = state_sensitivity(policy, checkpoint_sim.parents[2] / "team", robot, bins=(1, 3), ticks=2)
    scale = policy.pipelines[robot].action_norm.scale
    assert rep.episodes == 2 and rep.ticks == 4
    assert rep.cameras["ee_pos"] == pytest.approx(0.001 * scale[ey], rel=1e-4)  # the blanked cameras' move
    assert rep.cameras["gripper"] == 0.0
    top = rep.rows[0]
    assert top.name == policy.robots[robot].spec.state[d].name
    for b in (1, 3):  # both signs move it alike: the mean is the one-sided move, linear in the bins
        assert top.moves[b]["ee_pos"] == pytest.approx(10.0 * b * BIN * scale[ex], rel=1e-3)
        assert top.moves[b]["gripper"] == 0.0
    assert 10.0 * BIN * scale[ex] > 0.001 * scale[ey]  # one bin of this dim outweighs every camera, on every tick
    assert top.worst(1) == ("ee_pos", 1.0) and top.beyond[1]["gripper"] == 0.0
    assert all(m == 0.0 for r in rep.rows[1:] for per in r.moves.values() for m in per.values())
    assert all(v == 0.0 for r in rep.rows[1:] for per in r.beyond.values() for v in per.values())
    assert top.bin_size == pytest.approx(policy.pipelines[robot].state_norm.scale[d] * BIN)
    assert "ee_pos on 100% of ticks" in rep.lines()[2] and "on 0% of ticks" in rep.lines()[3]


def test_the_real_policy_is_probed_and_written(checkpoint_sim: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "s.json"
    data = checkpoint_sim.parents[2] / "team"
    code = main(["eval", "sensitivity", str(checkpoint_sim), str(data), "arx", "--ticks", "1", "--bins", "1",
                 "--out", str(out)])  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "arx: 2 ticks of 2 demonstrations" in printed
    got = json.loads(out.read_text())
    assert len(got["rows"]) == len(Policy.load(checkpoint_sim).robots["arx"].spec.state)
    assert all(np.isfinite(v) for r in got["rows"] for per in r["moves"].values() for v in per.values())


@pytest.mark.parametrize("robot, bins, ticks, message", [("nobody", (1,), 2, "serves"), ("kinova", (0,), 2, "--bins"),
                                                         ("kinova", (1,), 0, "--ticks")])  # fmt: skip
def test_bad_requests_are_refused(policy: Policy, checkpoint_sim: Path, robot, bins, ticks, message) -> None:
    with pytest.raises(ChorusError, match=message):
        state_sensitivity(policy, checkpoint_sim.parents[2] / "team", robot, bins=bins, ticks=ticks)


def test_the_cli_refuses_in_one_line(checkpoint_sim: Path, tmp_path: Path, capsys) -> None:
    code = main(["eval", "sensitivity", str(checkpoint_sim), str(tmp_path / "none"), "kinova"])
    err = capsys.readouterr().err
    assert code != 0 and "Traceback" not in err and err.strip()
