"""`chorus eval teacher`: teacher-forced plans against the demonstrations, across episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from chorus.cli import main
from chorus.errors import ChorusError
from chorus.eval import teacher
from chorus.eval.teacher import first_close, fit, teacher_probe
from chorus.policy import Policy


def test_fit_reads_gain_correlation_spread_and_error() -> None:
    shown = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    planned = np.stack([0.5 * shown[:, 0] + 2.0, np.array([0.0, 1.0, 0.0, 1.0])], axis=1)
    x, y = fit(planned, shown)
    assert x.gain == pytest.approx(0.5) and x.corr == pytest.approx(1.0)
    assert x.spread == pytest.approx(np.std([0, 1, 2, 3])) and x.error == pytest.approx(np.mean([2, 1.5, 1, 0.5]))
    assert np.isnan(y.gain) and np.isnan(y.corr) and y.spread == 0.0  # no spread shown: no gain to read


def test_first_close_is_the_first_close_after_an_open_command() -> None:
    assert first_close(np.array([0.0, 0.2, 0.7, 1.0, 0.0]), 0.5) == 2
    assert first_close(np.array([1.0, 1.0, 0.0, 0.0, 0.9]), 0.5) == 4  # starts closed: the close after it opens
    assert first_close(np.array([0.0, 0.3, 0.4]), 0.5) is None
    assert first_close(np.ones(3), 0.5) is None


@pytest.fixture(scope="module")
def policy(checkpoint_sim: Path) -> Policy:
    return Policy.load(checkpoint_sim)


def oracle(policy: Policy, monkeypatch) -> None:
    """Make ``policy`` answer each observation with its demonstrated chunk, and with every camera blanked
    with the middle of the range: a policy that follows its demonstrations exactly, through its cameras."""
    monkeypatch.setattr(teacher, "ITEM_KEYS", (*teacher.ITEM_KEYS, "actions"))

    def sample(items, noise=None):
        out = []
        for it in items:
            sees = any(v.any() for v in it["images"].values())
            out.append(it["actions"].numpy() if sees else np.zeros_like(it["actions"].numpy()))
        return np.stack(out)

    monkeypatch.setattr(policy, "sample", sample)


def test_a_policy_that_plans_its_demonstrations_reads_gain_one_and_blind_nothing(
    policy: Policy, checkpoint_sim: Path, monkeypatch
) -> None:
    oracle(policy, monkeypatch)
    data = checkpoint_sim.parents[2] / "team"
    for robot in ("arx", "kinova"):
        rep = teacher_probe(policy, data, robot, before=(2, 5))
        assert rep.without_close == 0 and [r.before for r in rep.rows] == [2, 5]
        for row in rep.rows:
            assert row.episodes == 2
            # the plan's own close comes exactly `before` ticks on: observation, chunk and close line up
            assert row.plan_closes == row.before and row.no_close == 0
            for a, b in zip(row.sees, row.blind, strict=True):
                assert a.error < 1e-5  # m: the demonstrated chunk, through the pipeline and back
                if a.spread > 1e-3:
                    assert a.gain == pytest.approx(1.0, abs=0.02) and a.corr > 0.99
                    assert b.gain == pytest.approx(0.0, abs=1e-6)  # blanked: one plan whatever the scene
        assert len(rep.lines()) == 2 + 2 * len(rep.axes)


def test_the_real_policy_is_probed_and_written(policy: Policy, checkpoint_sim: Path, tmp_path: Path, capsys) -> None:
    data = checkpoint_sim.parents[2] / "team"
    torch.manual_seed(0)
    out = tmp_path / "t.json"
    code = main(["eval", "teacher", str(checkpoint_sim), str(data), "kinova", "--before", "3", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "kinova: 2 of 2 demonstrations close the gripper" in printed and "ee_x" in printed
    rows = json.loads(out.read_text())["rows"]
    assert [r["before"] for r in rows] == [3] and all(np.isfinite(a["error"]) for a in rows[0]["sees"])


@pytest.mark.parametrize(
    "robot, before, message",
    [("nobody", (3,), "serves"), ("kinova", (0,), "--before"), ("kinova", (999,), "--before")],
)
def test_bad_requests_are_refused(policy: Policy, checkpoint_sim: Path, robot, before, message) -> None:
    with pytest.raises(ChorusError, match=message):
        teacher_probe(policy, checkpoint_sim.parents[2] / "team", robot, before=before)


def test_the_cli_refuses_in_one_line(checkpoint_sim: Path, tmp_path: Path, capsys) -> None:
    code = main(["eval", "teacher", str(checkpoint_sim), str(tmp_path / "none"), "kinova"])
    err = capsys.readouterr().err
    assert code != 0 and "Traceback" not in err and err.strip()
