"""Task scoring with the paper's half credit, on constructed outcomes and constructed physical states."""

from __future__ import annotations

import numpy as np
import pytest

from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.tasks.base import TABLE_Z
from chorus.sim.team import SimTeam
from tests.helpers import place_free_body


@pytest.mark.parametrize(
    ("outcome", "score"),
    [
        ({"arx_grasped": True, "kinova_grasped": True, "on_mat": True}, 1.0),
        ({"arx_grasped": True, "kinova_grasped": True, "on_mat": False}, 0.5),  # both held, missed the mat
        ({"arx_grasped": False, "kinova_grasped": True, "on_mat": False}, 0.5),  # only one secured its end
        ({"arx_grasped": True, "kinova_grasped": False, "on_mat": True}, 0.5),  # dragged onto the mat alone
        ({"arx_grasped": False, "kinova_grasped": False, "on_mat": True}, 0.0),  # pushed there, never grasped
        ({}, 0.0),
    ],
)
def test_basket_lift_credit(outcome: dict, score: float) -> None:
    task = get_task("basket_lift")
    task.outcome = dict(outcome)
    assert task.score() == score


@pytest.mark.parametrize(
    ("outcome", "score"),
    [
        ({"yam_held": True, "kinova_reached": True, "kinova_holds": True}, 1.0),
        ({"yam_held": True, "kinova_reached": True, "kinova_holds": False}, 0.5),  # reached, failed to grasp
        ({"yam_held": True, "kinova_reached": False, "kinova_holds": False}, 0.0),  # never reached
        ({"yam_held": False, "kinova_reached": True, "kinova_holds": False}, 0.0),  # the YAM never held it
        ({}, 0.0),
    ],
)
def test_handover_credit(outcome: dict, score: float) -> None:
    task = get_task("handover")
    task.outcome = dict(outcome)
    assert task.score() == score


def test_basket_on_mat_from_physical_state() -> None:
    team = SimTeam(get_task("basket_lift", TaskConfig((32, 32))), seed=0)
    task = team.task
    try:
        assert not task.on_mat(team.world)  # the start pose is off the mat
        mx, my = task.mat
        place_free_body(team, "basket", (mx, my, TABLE_Z + 0.01))
        assert task.on_mat(team.world)
        place_free_body(team, "basket", (mx + 0.1, my, TABLE_Z + 0.01))  # hanging over the mat's edge
        assert not task.on_mat(team.world)
        place_free_body(team, "basket", (mx, my, TABLE_Z + 0.15))  # held above it, not resting
        assert not task.on_mat(team.world)
        tilt = (np.cos(0.3), np.sin(0.3), 0.0, 0.0)  # rolled 34 degrees about x
        place_free_body(team, "basket", (mx, my, TABLE_Z + 0.01), tilt)
        assert not task.on_mat(team.world)
        team.task.track(team.world)  # nobody grasped: zero credit even on the mat
        assert team.score() == 0.0
    finally:
        team.close()


def test_handover_book_on_table_is_not_held() -> None:
    team = SimTeam(get_task("handover", TaskConfig((32, 32))), seed=0)
    try:
        team.advance_to(0.5)
        assert team.task.outcome["yam_held"] is False and team.task.outcome["kinova_holds"] is False
        assert team.task.outcome["kinova_grasped"] is False
        assert team.score() == 0.0
    finally:
        team.close()


@pytest.mark.parametrize(
    ("outcome", "score"),
    [
        ({"yam_grasped": True, "kinova_reached": True, "pulled": True}, 1.0),
        ({"yam_grasped": True, "kinova_reached": True, "pulled": False}, 0.5),  # began to reach, no pull
        ({"yam_grasped": True, "kinova_reached": False, "pulled": False}, 0.0),
        ({"yam_grasped": False, "kinova_reached": True, "pulled": False}, 0.0),
        ({}, 0.0),
    ],
)
def test_tape_measure_credit(outcome: dict, score: float) -> None:
    task = get_task("tape_measure")
    task.outcome = dict(outcome)
    assert task.score() == score


def test_tape_extension_from_physical_state() -> None:
    import mujoco

    from chorus.sim.tasks.tape_measure import PULL_SUCCESS

    team = SimTeam(get_task("tape_measure", TaskConfig((32, 32))), seed=0)
    try:
        w, task = team.world, team.task
        tab0 = task.tab_pos(w)
        adr = w.model.joint("blade").qposadr[0]
        w.data.qpos[adr] = PULL_SUCCESS + 0.02  # the blade drawn 12 cm out of the case
        mujoco.mj_forward(w.model, w.data)
        assert task.extension(w) == pytest.approx(PULL_SUCCESS + 0.02)
        assert task.tab_pos(w)[1] - tab0[1] == pytest.approx(PULL_SUCCESS + 0.02, abs=1e-6)
        task.track(w)
        assert task.outcome["pulled"] and team.score() == 1.0
        # Released, the spring winds the blade back in.
        team.advance_to(2.0)
        assert task.extension(w) < 0.02
    finally:
        team.close()
