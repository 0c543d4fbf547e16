"""three_robot_transport: scoring on constructed states, the team's coordination in the scripted demos
(YAM-1 starts with YAM-2 and pauses while YAM-2 re-centres), and the asymmetric-stream option."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from chorus.data.team import TeamDataset
from chorus.data.validate import validate_team
from chorus.errors import ChorusError
from chorus.sim.collect import collect
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.tasks.three_robot_transport import BASKET_HALF, BASKET_Y, WALL_HALF_T, WALL_Y, YAM_GAP
from chorus.sim.team import SimTeam, run_episode
from tests.helpers import place_free_body

TASK = "three_robot_transport"
DONE = {"door_opened": True, "kinova_cleared": True, "yam1_grasped": True, "yam2_grasped": True, "delivered": True}


@pytest.mark.parametrize(
    ("outcome", "score"),
    [
        (DONE, 1.0),
        ({**DONE, "collision": True}, 0.0),  # delivered, but something hit something on the way
        ({**DONE, "kinova_cleared": False}, 0.0),  # the Kinova never left the doorway
        ({**DONE, "door_opened": False}, 0.0),
        ({**DONE, "yam1_grasped": False}, 0.0),  # one YAM pushed it through alone
        ({**DONE, "delivered": False}, 0.0),  # no half credit on this task
        ({}, 0.0),
    ],
)
def test_credit(outcome: dict, score: float) -> None:
    task = get_task(TASK)
    task.outcome = dict(outcome)
    assert task.score() == score


@pytest.fixture
def team():
    t = SimTeam(get_task(TASK, TaskConfig((32, 32))), seed=0)
    yield t
    t.close()


def _move_base(team: SimTeam, robot: str, dx: float, dy: float) -> None:
    """Shift a robot's base by (dx, dy) in its own odometry frame."""
    w = team.world
    c = w.controllers[robot]
    w.data.qpos[c.base_qpos[0]] += dx
    w.data.qpos[c.base_qpos[1]] += dy
    mujoco.mj_forward(w.model, w.data)


def test_delivered_from_physical_state(team: SimTeam) -> None:
    task, w = team.task, team.world
    assert not task.delivered(w)  # the start: in the first room
    far = WALL_Y + WALL_HALF_T + BASKET_HALF[1] + 0.05
    place_free_body(team, "basket", (0.0, far, 0.01))
    assert task.delivered(w)
    place_free_body(team, "basket", (0.0, WALL_Y + WALL_HALF_T + 0.02, 0.01))  # straddling the door line
    assert not task.delivered(w)
    place_free_body(team, "basket", (0.0, far, 0.3))  # still carried, not put down
    assert not task.delivered(w)
    tilt = (np.cos(0.4), 0.0, np.sin(0.4), 0.0)  # tipped over on its side
    place_free_body(team, "basket", (0.0, far, 0.01), tilt)
    assert not task.delivered(w)


def test_collisions_robot_robot_frame_and_door(team: SimTeam) -> None:
    task, w = team.task, team.world
    assert task.collisions(w) == []  # the start pose is clear
    task.track(w)
    assert task.outcome["collision"] is False  # recorded, so an episode without one counts as 0, not unknown
    _move_base(team, "yam1", -0.3, 0.0)  # YAM-1 backs into the Kinova behind it
    assert ("kinova", "yam1") in task.collisions(w)
    _move_base(team, "yam1", 0.3, 0.0)
    # YAM-2 drives up to the wall beside the doorway (robot x is world +y, robot y is world -x)
    _move_base(team, "yam2", WALL_Y - (BASKET_Y - YAM_GAP) - 0.2, -0.55)
    assert ("yam2", "wall_r") in task.collisions(w)
    team.task.outcome = dict(DONE)
    team.task.track(w)
    assert team.task.outcome["collision"] and team.score() == 0.0


def test_the_kinova_touching_its_door_is_no_collision_but_a_yam_is(team: SimTeam) -> None:
    task, w = team.task, team.world
    _move_base(team, "kinova", 0.3, 0.0)  # chassis into the closed door
    assert ("kinova", "door") in w.collisions(static=("door",))
    assert not [h for h in task.collisions(w) if "door" in h]
    _move_base(team, "kinova", -0.3, 0.0)
    _move_base(team, "yam2", WALL_Y - (BASKET_Y - YAM_GAP) - 0.15, 0.0)  # drives straight into the closed door
    assert ("yam2", "door") in task.collisions(w)


def test_scripted_team_coordinates_like_the_paper() -> None:
    """The Kinova clears the doorway before YAM-2 goes; YAM-1 (which cannot see the doorway) starts only
    after YAM-2 starts, and stands still while YAM-2 re-centres on the doorway."""
    team = SimTeam(get_task(TASK, TaskConfig((32, 32))), seed=3)
    task = team.task
    log: list[tuple[float, np.ndarray, np.ndarray, bool]] = []

    def on_tick(t: float, tm: SimTeam) -> None:
        w = tm.world
        log.append((t, task.base_xy(w, "yam1"), task.base_xy(w, "yam2"), task.outcome.get("kinova_cleared", False)))

    from chorus.sim.team import scripted_controllers

    try:
        res = run_episode(team, scripted_controllers(team), on_tick=on_tick)
    finally:
        team.close()
    assert res.score == 1.0 and not res.outcome.get("collision", False)
    t = np.array([e[0] for e in log])
    y1 = np.array([e[1] for e in log])
    y2 = np.array([e[2] for e in log])
    cleared = np.array([e[3] for e in log])
    moved1 = t[np.argmax(y1[:, 1] > y1[0, 1] + 0.01)]
    moved2 = t[np.argmax(y2[:, 1] > y2[0, 1] + 0.01)]
    assert t[np.argmax(cleared)] < moved2 <= moved1
    # While YAM-2 steps sideways to the doorway's axis, YAM-1's base does not move toward the door.
    x0 = y2[0, 0]
    sidestep = (np.abs(y2[:, 0] - x0) > 0.25 * abs(x0)) & (np.abs(y2[:, 0]) > 0.2 * abs(x0))
    assert sidestep.sum() > 5  # ticks (~30 per s)
    during = y1[sidestep, 1]
    assert during.max() - during.min() < 0.02
    assert abs(y2[-1, 0]) < 0.01  # YAM-2 went through centred
    assert y1[-1, 1] - y1[0, 1] > 1.5  # and the team went through


def test_asymmetric_streams_cut_the_kinova_only(tmp_path: Path) -> None:
    report = collect(TASK, 2, tmp_path / "team", image_hw=(32, 32), short_streams={"kinova": 0.5}, workers=2)
    assert len(report.shortened["kinova"]) == 1  # exactly round(0.5 x 2) episodes cut
    assert report.success_rate == 1.0
    assert report.visibility == {"kinova": 1.0, "yam1": 1.0, "yam2": 1.0}  # each sees what it watches
    validate_team(tmp_path / "team")
    data = TeamDataset(tmp_path / "team")
    horizon = get_task(TASK).horizon_s
    for r in data.robots:
        full = round(horizon * r.spec.control_hz)
        lengths = [r.dataset.episode(i).length for i in range(2)]
        if r.name == "kinova":
            cut = report.shortened["kinova"][0]
            assert 0.3 * full <= lengths[cut] <= 0.7 * full + 1 and lengths[1 - cut] == full, lengths
        else:
            assert lengths == [full, full]
    with pytest.raises(ChorusError, match="the team has"):
        collect(TASK, 1, tmp_path / "other", short_streams={"arx": 0.5})
