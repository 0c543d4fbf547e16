"""Recording scripted demonstrations into team datasets, the collection rule, the video, the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chorus.data.team import TeamDataset
from chorus.data.validate import validate_team
from chorus.data.video import decode_all
from chorus.sim.collect import collect
from tests.helpers import run


@pytest.mark.parametrize("task", ["basket_lift", "handover", "tape_measure"])
def test_collect_writes_a_valid_team_at_each_robots_rate(tmp_path: Path, task: str) -> None:
    report = collect(task, 1, tmp_path / "team", image_hw=(32, 32))
    assert report.kept == 1 and report.success_rate == 1.0
    assert all(v == 1.0 for v in report.visibility.values())  # teammates and workspace always in view
    team = TeamDataset(tmp_path / "team")
    validate_team(tmp_path / "team")
    from chorus.sim.tasks import get_task

    spec = get_task(task)
    seconds = {r.name: r.dataset.episode(0).length / r.spec.control_hz for r in team.robots}
    assert max(seconds.values()) - min(seconds.values()) <= 1 / 15 + 1e-9  # one frame per own control tick
    if spec.record_tail_s is None:
        assert all(abs(s - spec.horizon_s) < 1e-6 for s in seconds.values())  # the whole horizon
    else:
        assert max(seconds.values()) < spec.horizon_s - 2.0  # stopped soon after success
    assert all(r.spec.cameras[0].height == 32 for r in team.robots)
    assert team.manifest.task == spec.task_text


@pytest.mark.parametrize("tail", [0.5, 1.5])
def test_recording_stops_its_tail_after_the_first_success(tail: float) -> None:
    from chorus.sim.tasks import TaskConfig, get_task
    from chorus.sim.team import SimTeam, run_episode, scripted_controllers

    firsts: list[float] = []

    def first_success(t: float, team: SimTeam) -> None:
        if not firsts and team.score() >= 1.0:
            firsts.append(t)

    results = []
    for stop in (None, tail):
        team = SimTeam(get_task("tape_measure", TaskConfig((16, 16))), seed=2)
        try:
            results.append(
                run_episode(team, scripted_controllers(team), on_tick=first_success, stop_after_success_s=stop)
            )
        finally:
            team.close()
    whole, cut = results
    assert whole.sim_seconds == get_task("tape_measure").horizon_s and whole.score == cut.score == 1.0
    assert tail <= cut.sim_seconds - firsts[0] <= tail + 1 / 30 + 1e-9


def test_collect_refuses_a_used_directory(tmp_path: Path, capsys) -> None:
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("keep me")
    code, _, err = run(capsys, "sim", "collect", "basket_lift", "--episodes", "1", "--out", tmp_path / "x")
    assert code == 2 and "not empty" in err and (tmp_path / "x" / "file").read_text() == "keep me"


def test_cli_bad_input_is_one_line(capsys, tmp_path: Path) -> None:
    for args, msg in (
        (("sim", "collect", "basket_lif", "--out", tmp_path / "a"), "did you mean 'basket_lift'"),
        (("sim", "play", "handover", "--policy", "pi05"), "unknown policy 'pi05'"),
        (("sim", "play", "handover", "--image-size", "4"), "8..512 px"),
        (("sim", "collect", "handover", "--episodes", "0", "--out", tmp_path / "b"), "at least 1"),
    ):
        code, _, err = run(capsys, *args)
        assert code == 2 and msg in err and err.count("\n") == 1, (args, err)


def test_play_writes_a_video_of_every_view(capsys, tmp_path: Path) -> None:
    out = tmp_path / "play.mp4"
    code, stdout, _ = run(capsys, "sim", "play", "handover", "--video", out, "--seconds", "1.0", "--image-size", "32")
    assert code == 0 and "score" in stdout
    frames = decode_all(out)
    assert len(frames) == 30 + 30  # 1 s at the YAM's 30 Hz, then the final frame held for a second
    h, w, _ = frames[0].shape
    assert (h, w) == (320, 320 + 2 * 160)  # overview | two robots, top above wrist
    assert frames[:, :, 320:].std() > 5  # the robots' own views are not blank
    assert not np.array_equal(frames[10, :, 320:480], frames[10, :, 480:])


def test_tasks_lists_every_task(capsys) -> None:
    code, out, _ = run(capsys, "sim", "tasks")
    tasks = ("basket_lift", "handover", "tape_measure", "three_robot_transport")
    assert code == 0 and all(t in out for t in tasks) and "30 Hz" in out


def test_perturbation_moves_the_book_and_the_scripted_kinova_recovers(capsys, tmp_path: Path) -> None:
    import json

    from chorus.sim.tasks import TaskConfig, get_task
    from chorus.sim.tasks.handover import HANDOVER_POINT
    from chorus.sim.team import SimTeam, run_episode, scripted_controllers

    ends = {}
    for side in ("left", "right", None):
        team = SimTeam(get_task("handover", TaskConfig((32, 32), perturb=side)), seed=3)
        try:
            res = run_episode(team, scripted_controllers(team))
            ends[side] = team.task.book(team.world)[0]
        finally:
            team.close()
        assert res.score == 1.0, side  # the sanity policy tracks the moved book and completes the grasp
    # perturbed, the book starts at the handover point (unperturbed it is presented anywhere within the spread)
    x0 = HANDOVER_POINT[0]
    assert ends["left"][0] < x0 - 0.07 and ends["right"][0] > x0 + 0.07
    code, out, _ = run(
        capsys,
        "sim",
        "perturb",
        "handover",
        "--side",
        "right",
        "--trials",
        "1",
        "--image-size",
        "32",
        "--out",
        tmp_path / "p.json",
    )
    assert code == 0 and "1/1" in out
    assert json.loads((tmp_path / "p.json").read_text())["results"]["right"][0]["score"] == 1.0
    code, _, err = run(capsys, "sim", "perturb", "basket_lift", "--trials", "1")
    assert code == 2 and "has no perturbation 'left'" in err


def test_collect_records_each_robots_look_target_in_its_arm_frame(tmp_path: Path) -> None:
    """observation.environment_state is the grasp target where the robot's end-effector actions live: at
    t = 0 it equals the handle in the arm mount's frame, and it moves with the basket from scene to scene."""
    from chorus.sim.collect import LOOK_TARGET_NAMES
    from chorus.sim.tasks import TaskConfig, get_task
    from chorus.sim.team import SimTeam

    collect("basket_lift", 2, tmp_path / "team", image_hw=(32, 32), seed=7)
    team = TeamDataset(tmp_path / "team")
    firsts = {}
    for r in team.robots:
        assert r.dataset.env_state_names == list(LOOK_TARGET_NAMES)
        for e in range(2):
            ep = r.dataset.episode(e)
            assert ep.env_state.shape == (ep.length, 3)
            firsts[r.name, e] = ep.env_state[0]
    for e, seed in enumerate((7, 8)):  # both scripted episodes succeed, so episode e is seed 7 + e
        sim = SimTeam(get_task("basket_lift", TaskConfig((32, 32))), seed=seed)
        try:
            for name in ("arx", "kinova"):
                o, rot = sim.world.controllers[name].base_frame(sim.world.data)
                handle = sim.task.grasp_target(sim.world, name)
                np.testing.assert_allclose(firsts[name, e], rot.T @ (handle - o), atol=1e-5)
        finally:
            sim.close()
    moved = np.linalg.norm(firsts["arx", 1] - firsts["arx", 0])
    assert moved > 0.005  # the basket is placed anew in each scene
