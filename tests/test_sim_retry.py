"""Retry demonstrations: in a share of episodes a demonstrator that can retry (handover's Kinova, tape_measure's
YAM and Kinova) closes its first grasp on air, feels the empty grip, opens and grasps again; the recording keeps
what it meant (never a close on air), the scene stays the seed's, and bad requests (any demonstrator value out
of range, a task that cannot retry) are refused before anything is written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chorus.cli import main
from chorus.data.team import TeamDataset
from chorus.errors import ChorusError
from chorus.sim.collect import collect
from chorus.sim.demonstrators import Demonstrators
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.tasks.basket_lift import BasketLift
from chorus.sim.team import SimTeam, run_episode, scripted_controllers
from chorus.sim.teleop import MissedGrasp

SHUT = MissedGrasp.EMPTY  # the measured gripper past which a closed grip holds nothing
#: every demonstrator that can retry
RETRYING = [("handover", "kinova"), ("tape_measure", "yam"), ("tape_measure", "kinova")]


def rises(command: np.ndarray) -> int:
    """How many times a gripper command goes from open (< 0.5) to closed (>= 0.5)."""
    closed = command >= 0.5
    return int(np.sum(closed[1:] & ~closed[:-1]) + closed[0])


def scripts_of(controllers: dict) -> dict:
    """robot -> its scripted operator (the object behind each controller)."""
    return {
        n: next(c.cell_contents for c in f.__closure__ if hasattr(c.cell_contents, "regrasp"))
        for n, f in controllers.items()
    }


def episode(share: float, seed: int, task: str = "handover", only: str | None = None):
    """(result, robot -> script, the scene: every body's starting place) of one recorded scripted episode;
    ``only``: the one robot that may retry (its teammates' retries turned off, so that one retry fits the
    task's horizon)."""
    team = SimTeam(get_task(task, TaskConfig((16, 16))), seed=seed)
    try:
        ctl = scripted_controllers(team, Demonstrators(retry_share=share))
        scripts = scripts_of(ctl)
        for name, script in scripts.items():
            if only is not None and name != only:
                script.op.retry = None
        scene = team.world.model.body_pos.copy()  # (bodies, 3)
        res = run_episode(team, ctl, record=True, stop_after_success_s=team.task.record_tail_s)
        return res, scripts, scene
    finally:
        team.close()


@pytest.fixture(scope="module")
def retried():
    return {(task, robot): {seed: episode(1.0, seed, task, robot) for seed in range(3)} for task, robot in RETRYING}


@pytest.mark.parametrize(("task", "robot"), RETRYING)
def test_a_retrying_robot_closes_on_air_feels_it_and_grasps_again(retried, task: str, robot: str) -> None:
    kinds, succeeded = set(), 0
    for seed, (res, scripts, _) in retried[task, robot].items():
        script = scripts[robot]
        shut = np.array(res.recordings[robot].states)[:, -1]  # (T,) the measured gripper
        held = np.flatnonzero(shut > 0.3)
        # it shut on nothing (past the empty reading), opened again, and then closed on the object
        empty = np.flatnonzero(shut > SHUT)
        assert empty.size and held.size, seed
        reopened = np.flatnonzero(shut[empty[0] :] < 0.2)
        assert reopened.size, seed
        after = shut[empty[0] + reopened[0] :]
        assert ((after > 0.3) & (after < SHUT)).any() and script.regrasp.tries == 1, seed
        succeeded += res.score == 1.0
        wide = script.regrasp.first_wide  # (3,) where the first close was aimed, off the grasp point
        inside = [np.all((lo <= wide) & (wide <= hi)) for lo, hi in (np.array(b).T for b in script.MISSES)]
        kind = np.flatnonzero(inside).tolist()
        assert len(kind) == 1 and np.abs(wide).max() >= 0.035, (seed, wide)
        kinds.add(kind[0])
    assert len(kinds) >= 2  # the misses are of several kinds
    # the scripted retry succeeds (one in three may not: a handover book may fall; a retry takes 4-5 s of
    # tape_measure's 20, and a slow episode runs out of time)
    assert succeeded >= 2


@pytest.mark.parametrize(("task", "robot"), RETRYING)
def test_the_recording_keeps_what_the_operator_meant_never_the_close_on_air(retried, task: str, robot: str) -> None:
    for seed, (res, _, _) in retried[task, robot].items():
        rec = res.recordings[robot]
        command = np.array(rec.actions)[:, -1]  # (T,) the recorded gripper command
        shut = np.array(rec.states)[:, -1]
        assert rises(command) == 1, seed  # one close, on the object: the close on air is recorded as open
        first_empty = int(np.flatnonzero(shut > SHUT)[0])
        assert command[first_empty] < 0.5, seed  # while the grip is shut on air the label says "open"


def test_a_share_only_decides_whether_an_episode_misses() -> None:
    # the same generator at two shares: where both miss, the miss is the same, so a share changes no draw
    kinds = (((0.0, 0.0), (0.0, 0.0), (0.035, 0.05)), ((0.06, 0.08), (0.0, 0.0), (0.0, 0.01)))
    a, b = (MissedGrasp(s, np.random.default_rng(7)) for s in (0.3, 1.0))
    both = [(a.draw(kinds), b.draw(kinds)) for _ in range(200)]
    assert all(x is None or np.array_equal(x, y) for x, y in both)
    share = np.mean([x is not None for x, _ in both])
    assert 0.2 < share < 0.4 and all(y is not None for _, y in both)


@pytest.mark.parametrize("task", ["handover", "tape_measure"])
def test_retries_leave_the_scene_and_an_episode_that_does_not_miss_as_the_protocols(task: str) -> None:
    robot = "kinova"
    plain, _, plain_scene = episode(0.0, 0, task)
    never, never_scripts, never_scene = episode(1e-9, 0, task)  # the draw says no miss
    missed, _, missed_scene = episode(1.0, 0, task, robot)
    np.testing.assert_array_equal(plain_scene, never_scene)
    np.testing.assert_array_equal(plain_scene, missed_scene)
    for script in never_scripts.values():
        assert script.regrasp.tries == 0 and not script.regrasp.first_wide.any()
    for name in plain.recordings:
        a, b = (np.array(r.recordings[name].actions) for r in (plain, never))
        np.testing.assert_array_equal(a, b)
    assert len(missed.recordings[robot].actions) > len(plain.recordings[robot].actions)  # the retry takes time


def test_a_task_that_names_a_retrying_robot_without_misses_is_refused(monkeypatch) -> None:
    monkeypatch.setattr(BasketLift, "retries", ("kinova",))
    team = SimTeam(get_task("basket_lift", TaskConfig((16, 16))), seed=0)
    try:
        with pytest.raises(ChorusError, match="no misses"):
            scripted_controllers(team, Demonstrators(retry_share=0.5))
    finally:
        team.close()


@pytest.mark.parametrize(
    ("field", "what", "bad"),
    [
        *(("reach_noise", "reach noise", b) for b in (-0.01, 0.2, float("nan"))),
        *(("wrist_wander", "wrist wander", b) for b in (-0.01, 0.5, float("nan"))),
        *(("retry_share", "retry share", b) for b in (-0.1, 1.5, float("nan"))),
    ],
)
def test_a_bad_demonstrator_value_is_refused(field: str, what: str, bad: float, tmp_path: Path, capsys) -> None:
    """Each of the demonstrators' values, out of range (or NaN), is refused by the API and by `chorus sim
    collect` with a message naming it, no traceback and no directory left behind."""
    team = SimTeam(get_task("handover", TaskConfig((16, 16))), seed=0)
    try:
        with pytest.raises(ChorusError, match=what):
            scripted_controllers(team, Demonstrators(**{field: bad}))
    finally:
        team.close()
    flag = "--" + field.replace("_", "-")
    code = main(["sim", "collect", "handover", "--episodes", "1", "--out", str(tmp_path / "t"), flag, str(bad)])
    err = capsys.readouterr().err
    assert code != 0 and what in err and "Traceback" not in err
    assert not (tmp_path / "t").exists()


def test_a_task_without_a_retrying_demonstrator_is_refused_before_anything_is_written(tmp_path: Path, capsys) -> None:
    with pytest.raises(ChorusError, match="no demonstrator of it can miss"):
        collect("basket_lift", 1, tmp_path / "a", image_hw=(16, 16), demonstrators=Demonstrators(retry_share=0.4))
    out = str(tmp_path / "b")
    code = main(["sim", "collect", "basket_lift", "--episodes", "1", "--out", out, "--retry-share", "0.4"])
    err = capsys.readouterr().err
    assert code != 0 and "tape_measure's YAM and Kinova" in err and "Traceback" not in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_collect_writes_the_meant_commands_of_a_retry(tmp_path: Path) -> None:
    collect("handover", 1, tmp_path / "r", image_hw=(16, 16), demonstrators=Demonstrators(retry_share=1.0))
    ep = TeamDataset(tmp_path / "r").robot("kinova").dataset.episode(0)
    res, _, _ = episode(1.0, 0)  # the dataset holds that episode
    np.testing.assert_allclose(ep.action, np.array(res.recordings["kinova"].actions)[: ep.length], atol=1e-6)
    assert rises(ep.action[:, -1]) == 1 and (ep.state[:, -1] > SHUT).any()
