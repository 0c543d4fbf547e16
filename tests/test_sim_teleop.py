"""The scripted operators' reach: a rough first reach, then aligning above the target before descending, and
a rest at the bottom before closing."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from chorus.sim.tasks import TaskConfig, get_task, handover, tape_measure
from chorus.sim.tasks.basket_lift import _BasketScript
from chorus.sim.team import SimTeam, run_episode


def _handle(team: SimTeam, robot: str) -> np.ndarray:
    return team.task.handle_pos(team.world, robot)


@contextlib.contextmanager
def _drive(
    seed: int,
    horizon_s: float,
    task: str = "basket_lift",
    target: Callable[[SimTeam, str], np.ndarray] = _handle,
    alter: Callable[[dict], None] | None = None,
) -> Iterator[tuple[SimTeam, dict[str, list[tuple[str, np.ndarray, np.ndarray]]]]]:
    """A scripted episode without cameras; per robot and tick: (phase, goal, ``target``: basket_lift's handle
    position by default). ``alter`` may change the scripts before the episode. The team is closed on exit."""
    team = SimTeam(get_task(task, TaskConfig((16, 16))), seed=seed)
    scripts = team.task.operators(team.world, team.rng)
    if alter is not None:
        alter(scripts)
    trace: dict[str, list] = {r: [] for r in scripts}

    def controller(robot: str):
        def act(t: float, _obs: dict) -> np.ndarray:
            a = scripts[robot].action(t)
            op = scripts[robot].op
            goal = None if op.goal is None else op.goal.copy()
            trace[robot].append((op.phase, goal, target(team, robot)))
            return a

        act.privileged = True  # type: ignore[attr-defined]
        return act

    try:
        run_episode(team, {r: controller(r) for r in scripts}, horizon_s=horizon_s)
        yield team, trace
    finally:
        team.close()


def _first(trace: list, phase: str) -> int:
    return next(i for i, (p, _, _) in enumerate(trace) if p == phase)


@pytest.mark.parametrize("seed", [0, 1])
def test_first_reach_is_rough_then_the_hand_aligns_above_the_handle(seed: int) -> None:
    with _drive(seed, horizon_s=8.0) as (team, trace):
        misses = []
        for tr in trace.values():
            _, goal, handle = tr[_first(tr, "approach")]
            miss = np.linalg.norm(goal[:2] - handle[:2])
            assert miss <= _BasketScript.REACH_ERROR * np.sqrt(2) + 0.005  # clipped per axis (+ jitter)
            misses.append(miss)
            i = _first(tr, "descend")  # aligned first, and the descent starts right above the handle
            assert _first(tr, "align") < i
            assert np.linalg.norm(tr[i][1][:2] - tr[i][2][:2]) < 0.005
        assert max(misses) > 0.005  # the first reach is off, so the demonstrations show a correction
        assert team.task.outcome.get("arx_grasped") and team.task.outcome.get("kinova_grasped")


def test_exact_reach_goes_straight_to_the_descent(monkeypatch) -> None:
    monkeypatch.setattr(_BasketScript, "REACH_ERROR", 0.0)
    with _drive(0, horizon_s=6.0) as (_, trace):
        for tr in trace.values():
            phases = [p for p, _, _ in tr]
            assert "align" not in phases and "descend" in phases
            _, goal, handle = tr[_first(tr, "approach")]
            assert np.linalg.norm(goal[:2] - handle[:2]) < 0.008  # jitter only (<= 2 mm per axis, 3 sigma)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_hand_rests_at_the_bottom_before_closing(seed: int) -> None:
    with _drive(seed, horizon_s=9.0) as (team, trace):
        hz = 10.0  # both basket_lift robots
        for tr in trace.values():
            phases = [p for p, _, _ in tr]
            s, c = _first(tr, "settle"), _first(tr, "close")
            assert phases[s - 1] == "descend" and set(phases[s:c]) == {"settle"}
            assert abs((c - s) / hz - _BasketScript.DWELL) <= 1.0 / hz + 1e-9
            goals = np.stack([g for _, g, _ in tr[s:c]])
            assert np.ptp(goals, axis=0).max() < 1e-9  # resting: the goal does not move while settling
        assert team.task.outcome.get("arx_grasped") and team.task.outcome.get("kinova_grasped")


def test_no_dwell_closes_right_after_the_descent(monkeypatch) -> None:
    monkeypatch.setattr(_BasketScript, "DWELL", 0.0)
    with _drive(0, horizon_s=8.0) as (_, trace):
        for tr in trace.values():
            phases = [p for p, _, _ in tr]
            assert "settle" not in phases
            assert phases[_first(tr, "close") - 1] == "descend"


def _yam_grasp(team: SimTeam, robot: str) -> np.ndarray:
    return team.task.grasp_point(team.world, robot)


@pytest.mark.parametrize(
    ("task", "script", "held"),
    [("tape_measure", tape_measure._YamScript, "yam_grasped"), ("handover", handover._YamScript, "yam_held")],
)
def test_the_yam_reaches_roughly_aligns_and_rests_before_closing(task: str, script: type, held: str) -> None:
    with _drive(0, 10.0, task, _yam_grasp) as (team, trace):
        tr = trace["yam"]
        phases = [p for p, _, _ in tr]
        a, d, s, c = (_first(tr, p) for p in ("align", "descend", "settle", "close"))
        assert _first(tr, "approach") < a < d < s < c
        _, goal, grasp = tr[_first(tr, "approach")]
        assert np.linalg.norm(goal[:2] - grasp[:2]) <= script.REACH_ERROR * np.sqrt(2) + 0.005
        assert np.linalg.norm(tr[d][1][:2] - tr[d][2][:2]) < 0.005  # the descent starts right above the grasp
        assert set(phases[s:c]) == {"settle"} and abs((c - s) / 30.0 - script.DWELL) <= 1 / 30 + 1e-9
        drop = tr[d - 1][1][2] - tr[d][1][2]  # from the aligned goal above to the bottom
        assert drop > 0.07 and (s - d) / 30.0 >= drop / script.DESCEND_SPEED - 1 / 30  # a slow descent
        assert team.task.outcome.get(held)  # and the grasp holds


def test_some_yam_descents_stop_part_way_then_go_on_down(monkeypatch: pytest.MonkeyPatch) -> None:
    script = tape_measure._YamScript
    monkeypatch.setattr(script, "HESITATE", 0.5)  # off in every task now; tried on tape_measure (docs/sim.md)
    with _drive(1, 10.0, "tape_measure", _yam_grasp) as (team, trace):  # seed 0 does not hesitate, 1 does
        tr = trace["yam"]
        phases = [p for p, _, _ in tr]
        p, h, d, c = (_first(tr, x) for x in ("part_descend", "hesitate", "descend", "close"))
        assert _first(tr, "align") < p < h < d < c
        above = tr[h][1][2] - tr[h][2][2]  # the goal held while hesitating, above the grasp point
        assert script.HESITATE_Z[0] - 0.003 <= above <= script.HESITATE_Z[1] + 0.003
        assert set(phases[h:d]) == {"hesitate"}
        assert all(np.array_equal(g, tr[h][1]) for _, g, _ in tr[h:d])  # still, not creeping down
        assert script.HESITATE_S[0] <= (d - h) / 30.0 <= script.HESITATE_S[1] + 1 / 30
        assert tr[d][1][2] - tr[d][2][2] < 0.005  # then all the way down
        assert team.task.outcome.get("yam_grasped")  # and the grasp still holds


@pytest.mark.parametrize("seed", [0, 1])
def test_the_handover_kinova_reaches_roughly_aligns_and_rests_before_closing(seed: int) -> None:
    script = handover._KinovaScript
    with _drive(seed, 18.0, "handover", _yam_grasp) as (team, trace):
        tr = trace["kinova"]
        phases = [p for p, _, _ in tr]
        r, a, d, s, c = (_first(tr, p) for p in ("approach", "align", "descend", "settle", "close"))
        assert _first(tr, "drive") < r < a < d < s < c
        first = np.linalg.norm(tr[r][1][:2] - tr[r][2][:2])  # the rough reach, above the book's free side
        assert first <= script.REACH_ERROR * np.sqrt(2) + 0.005
        assert np.linalg.norm(tr[d][1][:2] - tr[d][2][:2]) < 0.005  # aligned: the descent starts right above
        assert set(phases[s:c]) == {"settle"} and abs((c - s) / 15.0 - script.DWELL) <= 1 / 15 + 1e-9
        assert team.task.outcome.get("kinova_holds")  # the YAM let go and the Kinova has the book
        assert team.task.outcome.get("kinova_grasped")


def test_the_handover_kinova_grasp_is_its_own_event_when_the_yam_never_lets_go() -> None:
    """kinova_grasped splits the last step: the Kinova got hold of the lifted book, whether or not the YAM
    released it (kinova_holds needs both)."""

    def never_release(scripts: dict) -> None:
        op = scripts["yam"].op
        reacts = op.reacts
        op.reacts = lambda event, happening, t, **kw: event != "kinova_holds" and reacts(event, happening, t, **kw)

    with _drive(0, 18.0, "handover", _yam_grasp, alter=never_release) as (team, trace):
        assert "release" not in {p for p, _, _ in trace["yam"]}
        assert team.task.outcome["kinova_grasped"] and team.task.outcome["yam_holds"]
        assert not team.task.outcome["kinova_holds"] and team.score() == 0.5


def test_the_handover_yam_presents_the_book_at_varied_places_and_the_kinova_follows() -> None:
    """Revision 9: unperturbed, the book is presented up to PRESENT_SPREAD sideways of the handover point,
    and the scripted Kinova takes it wherever it is — demonstrations of following the book, which Q2's
    shifted book asks of the policy. Under perturbation it starts from the handover point itself."""
    from chorus.sim.team import scripted_controllers

    dxs = []
    for seed in range(12):
        task = get_task("handover", TaskConfig((16, 16)))
        SimTeam(task, seed=seed).close()
        dxs.append(task.present_dx)
    assert max(dxs) - min(dxs) > 1.2 * handover.PRESENT_SPREAD and max(map(abs, dxs)) <= handover.PRESENT_SPREAD
    perturbed = get_task("handover", TaskConfig((16, 16), perturb="left"))
    SimTeam(perturbed, seed=0).close()
    assert perturbed.present_dx == 0.0
    for seed in (int(np.argmin(dxs)), int(np.argmax(dxs))):  # the two presentations farthest apart
        team = SimTeam(get_task("handover", TaskConfig((16, 16))), seed=seed)
        taken: list[float] = []

        def on_tick(_t: float, tm: SimTeam, taken=taken) -> None:
            if not taken and tm.world.grasping("kinova", {tm.world.geom_id("book")}):
                taken.append(float(tm.task.book(tm.world)[0][0]))

        try:
            res = run_episode(team, scripted_controllers(team), on_tick=on_tick)
        finally:
            team.close()
        assert res.score == 1.0 and taken, res.outcome
        assert taken[0] == pytest.approx(dxs[seed] + handover.HANDOVER_POINT[0], abs=0.02)
