"""Wandering wrists in scripted demonstrations: every operator's commanded orientation turns by slow,
bounded sines, the measured wrist follows, the scripts still succeed, and the scene stays the seed's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chorus.data.team import TeamDataset
from chorus.sim.collect import collect
from chorus.sim.demonstrators import Demonstrators
from chorus.sim.robots import euler_to_mat, quat_to_mat
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.team import SimTeam, run_episode, scripted_controllers
from chorus.sim.teleop import WristWander

AMP = 0.02
ROT = {"kinova": slice(6, 10), "yam": slice(6, 9)}  # ee_rot: a quaternion (Kinova), roll pitch yaw (YAM)


def rotation(robot: str, v: np.ndarray) -> np.ndarray:
    return quat_to_mat(v) if robot == "kinova" else euler_to_mat(v)


def angle(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (rad) between two rotation matrices."""
    return float(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0)))


def hold_angles(rec, robot: str, which: str) -> np.ndarray:
    """(T,) per tick of the robot's closed gripper command: the angle of its commanded (``action``) or measured
    (``state``) wrist from the episode's median hold orientation."""
    acts, vals = np.array(rec.actions), np.array(getattr(rec, which + "s"))
    hold = acts[:, -1] >= 0.5
    mats = [rotation(robot, v[ROT[robot]].astype(np.float64)) for v in vals[hold]]
    ref = rotation(robot, np.median(acts[hold][:, ROT[robot]], axis=0).astype(np.float64))
    return np.array([angle(ref, m) for m in mats])


def episode(wander: float, seed: int = 0):
    team = SimTeam(get_task("handover", TaskConfig((16, 16))), seed=seed)
    try:
        res = run_episode(team, scripted_controllers(team, Demonstrators(wrist_wander=wander)), record=True)
        return res, team.task.present_dx, team.task.book_start
    finally:
        team.close()


@pytest.fixture(scope="module")
def runs():
    return {w: episode(w) for w in (0.0, AMP)}


def test_the_wander_is_slow_bounded_and_its_own() -> None:
    w = WristWander(AMP, np.random.default_rng(0))
    t = np.arange(0.0, 20.0, 0.01)
    ang = np.array([w.angles(x) for x in t])  # (T, 3)
    peak = np.abs(ang).max(0)
    assert (peak <= AMP + 1e-12).all() and (peak >= AMP / 4 - 1e-3).all()  # each axis within [A/4, A]
    assert np.abs(np.diff(ang, axis=0)).max() < AMP * 2 * np.pi / 1.5 * 0.01 + 1e-9  # no faster than 1.5 s
    for a, b in zip(ang.T, ang.T[1:], strict=False):  # the axes wander apart, not as one
        assert abs(np.corrcoef(a, b)[0, 1]) < 0.99
    r = w.rotation(3.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert 0.0 < angle(np.eye(3), r) <= np.sqrt(3) * AMP
    other = WristWander(AMP, np.random.default_rng(1))
    assert not np.allclose(other.angles(3.0), w.angles(3.0))


def test_without_wander_the_demonstrated_wrist_holds_still(runs) -> None:
    res, _, _ = runs[0.0]
    assert res.score == 1.0
    for robot in ("kinova", "yam"):
        assert hold_angles(res.recordings[robot], robot, "action").max() < 1e-3  # one command through the hold


def test_with_wander_the_wrist_moves_through_the_hold_and_the_task_still_succeeds(runs) -> None:
    res, _, _ = runs[AMP]
    assert res.score == 1.0  # the scripts still hand the book over
    for robot in ("kinova", "yam"):
        cmd = hold_angles(res.recordings[robot], robot, "action")
        assert 0.004 < cmd.max() < np.sqrt(3) * AMP + 0.005, (robot, cmd.max())  # mrad-scale, bounded by A
        measured = hold_angles(res.recordings[robot], robot, "state")
        assert np.percentile(measured, 90) > 0.003, robot  # the measured wrist follows its command
    # the Kinova's measured wrist, which without wander sits within 1 mrad of its command while it holds
    clean = hold_angles(runs[0.0][0].recordings["kinova"], "kinova", "state")
    wandering = hold_angles(res.recordings["kinova"], "kinova", "state")
    assert np.median(wandering) > 3 * max(np.median(clean), 1e-4)


def test_the_scene_is_the_seeds_with_or_without_wander(runs) -> None:
    (_, dx0, book0), (_, dx1, book1) = runs[0.0], runs[AMP]
    assert dx0 == dx1 and book0 == book1  # the wander draws from a generator of its own


def test_wander_is_reproducible() -> None:
    a, _, _ = episode(AMP, seed=2)
    b, _, _ = episode(AMP, seed=2)
    for name in a.recordings:
        np.testing.assert_array_equal(np.array(a.recordings[name].actions), np.array(b.recordings[name].actions))


def test_collect_records_the_wandering_command(tmp_path: Path) -> None:
    collect("handover", 1, tmp_path / "clean", image_hw=(16, 16))
    collect("handover", 1, tmp_path / "wander", image_hw=(16, 16), demonstrators=Demonstrators(wrist_wander=AMP))
    clean, wander = (TeamDataset(tmp_path / d).robot("kinova").dataset.episode(0) for d in ("clean", "wander"))
    res, _, _ = episode(AMP)  # the dataset holds that episode's commands, wander included
    np.testing.assert_allclose(wander.action, np.array(res.recordings["kinova"].actions)[: wander.length], atol=1e-6)
    n = min(clean.length, wander.length)
    assert np.abs(wander.action[:n, ROT["kinova"]] - clean.action[:n, ROT["kinova"]]).max() > 0.002
