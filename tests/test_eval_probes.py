"""`chorus eval probe` on policies whose dependence is known: one that plans from its state only, one
that plans from its cameras only (the probe must tell them apart); and `chorus eval grasps`' report."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from chorus.cli import main
from chorus.errors import ChorusError
from chorus.eval.probes import probe
from chorus.sim.tasks import get_task


class _Reads:
    """A stand-in policy for basket_lift's ARX whose chunk's ee_x comes from one input only."""

    def __init__(self, source: str) -> None:
        placement = next(p for p in get_task("basket_lift").robots() if p.name == "arx")
        self.spec = placement.spec
        self.robots = {"arx": SimpleNamespace(spec=self.spec)}
        d = self.spec.state_dim
        state = SimpleNamespace(q01=np.full(d, -1.0), q99=np.full(d, 3.0))  # middle: 1.0 everywhere
        self.stats = {"arx": SimpleNamespace(state=state)}
        self.source = source
        self.x = self.spec.action_names.index("ee_x")

    def infer(self, robot: str, query: dict) -> np.ndarray:
        chunk = np.zeros((10, self.spec.action_dim), np.float32)  # (H, D)
        if self.source == "state":
            chunk[:, self.x] = float(np.asarray(query["state"]).sum())
        else:
            chunk[:, self.x] = float(np.mean([np.asarray(v, np.float32).mean() for v in query["images"].values()]))
        return chunk


def test_a_state_reading_policy_moves_with_a_blank_state_and_not_with_blank_cameras() -> None:
    rep = probe(_Reads("state"), "basket_lift", "arx", scenes=2, draws=2)
    assert rep.ends.shape == (2, 2, 2)
    assert np.all(rep.blank_cameras == 0.0)
    assert np.all(rep.blank_state > 0.0)
    assert np.all(rep.within == 0.0)  # the stand-in draws no noise
    assert "blank cameras move it 0.0 cm" in rep.lines()[0]


def test_a_camera_reading_policy_moves_with_blank_cameras_and_the_scene() -> None:
    rep = probe(_Reads("images"), "basket_lift", "arx", scenes=3, draws=1)
    assert np.all(rep.blank_state == 0.0)
    assert np.all(rep.blank_cameras > 0.0)
    assert rep.across[0] > 0.0  # the scenes' pictures differ, so do the plans


class _Follows(_Reads):
    """A stand-in whose chunk ends at a known fraction of its look target on each scene (it is told the
    targets, in the order the probe visits the scenes: three queries a scene at one draw)."""

    def __init__(self, targets: np.ndarray, gain: tuple[float, float]) -> None:
        super().__init__("state")
        self.targets, self.gain, self.calls = targets, np.asarray(gain), 0
        self.y = self.spec.action_names.index("ee_y")

    def infer(self, robot: str, query: dict) -> np.ndarray:
        chunk = np.zeros((10, self.spec.action_dim), np.float32)  # (H, D)
        end = 0.3 + self.gain * self.targets[self.calls // 3]
        chunk[-1, [self.x, self.y]] = end
        self.calls += 1
        return chunk


def _look_targets(seeds: range) -> np.ndarray:
    from chorus.sim.team import SimTeam

    out = []
    for s in seeds:
        team = SimTeam(get_task("basket_lift"), seed=s)
        try:
            out.append(team.task.look_target(team.world, "arx")[:2])
        finally:
            team.close()
    return np.array(out)


def test_the_probe_measures_how_far_a_plan_follows_its_target() -> None:
    targets = _look_targets(range(1000, 1004))
    assert np.all(targets.std(0) > 0.005)  # the basket moves between these scenes
    rep = probe(_Follows(targets, (0.5, 1.0)), "basket_lift", "arx", scenes=4, draws=1)
    np.testing.assert_allclose(rep.targets, targets)
    gain, corr = rep.follows
    np.testing.assert_allclose(gain, [0.5, 1.0], atol=1e-4)  # float32 chunks
    np.testing.assert_allclose(corr, [1.0, 1.0], atol=1e-4)
    assert "slope x 0.50, y 1.00 (correlation 1.00, 1.00)" in rep.lines()[-1]
    still = probe(_Reads("state"), "basket_lift", "arx", scenes=4, draws=1)  # the t = 0 state: one place
    np.testing.assert_allclose(still.follows[0], [0.0, 0.0], atol=1e-9)


def test_the_probe_does_not_fit_a_slope_to_two_scenes() -> None:
    rep = probe(_Reads("state"), "basket_lift", "arx", scenes=2, draws=1)
    assert rep.targets is not None and rep.follows is None
    assert "too few or too still to fit" in rep.lines()[-1]


def test_probe_refuses_an_unknown_robot() -> None:
    with pytest.raises(ChorusError, match="knows no robot 'yam'"):
        probe(_Reads("state"), "basket_lift", "yam")


class _FollowsSolo(_Follows):
    """The same, on a pretraining skill: it also records the instruction each query carries."""

    def __init__(self, targets: np.ndarray, gain: tuple[float, float]) -> None:
        super().__init__(targets, gain)
        self.texts: list[str | None] = []

    def infer(self, robot: str, query: dict) -> np.ndarray:
        self.texts.append(query.get("task"))
        return super().infer(robot, query)


def test_the_probe_takes_a_pretraining_skill_and_tells_the_policy_its_instruction() -> None:
    from chorus.sim.pretrain import SoloTask
    from chorus.sim.team import SimTeam

    targets, texts = [], []
    for s in range(1000, 1004):
        team = SimTeam(SoloTask("arx", "reach"), seed=s)
        try:
            targets.append(team.task.look_target(team.world, "arx")[:2])
            texts.append(team.task.task_text)
        finally:
            team.close()
    targets = np.array(targets)
    assert np.all(targets.std(0) > 0.01) and len(set(texts)) > 1  # the ball moves, its colour changes
    stand_in = _FollowsSolo(targets, (1.0, 0.25))
    rep = probe(stand_in, "reach", "arx", scenes=4, draws=1)
    np.testing.assert_allclose(rep.follows[0], [1.0, 0.25], atol=1e-4)
    assert stand_in.texts == [t for t in texts for _ in range(3)]  # the plan, blank cameras, blank state
    assert all(t.startswith("reach the ") and t.endswith(" ball") for t in texts)


def test_a_pretraining_skill_takes_an_embodiment_and_an_unknown_task_names_both_kinds() -> None:
    from chorus.eval.probes import probe_task

    with pytest.raises(ChorusError, match="takes an embodiment as its robot"):
        probe_task("reach", "yam_1")
    with pytest.raises(ChorusError, match="or a pretraining task: reach, pick_place, push, drawer"):
        probe_task("reachh", "arx")


def test_the_probe_asks_in_the_scenes_it_is_given_and_a_team_task_refuses_them() -> None:
    from chorus.eval.probes import probe_task
    from chorus.sim.solo_scene import SoloScene

    class _Sees(_FollowsSolo):
        def infer(self, robot: str, query: dict) -> np.ndarray:
            self.images = [*getattr(self, "images", []), query["images"]["top"].copy()]
            return super().infer(robot, query)

    hard = SoloScene(object_scale=2.0, distractors=2)
    seen = []
    for scene in (None, hard):
        stand_in = _Sees(np.zeros((2, 2)), (0.0, 0.0))
        probe(stand_in, "reach", "arx", scenes=2, draws=1, scene=scene)
        seen.append(stand_in.images[0].astype(int))
    assert np.abs(seen[0] - seen[1]).sum(-1).astype(bool).sum() > 60  # a larger ball and two more
    assert probe_task("reach", "arx", scene=hard).solo_scene == hard
    with pytest.raises(ChorusError, match="the team task 'basket_lift' has its own"):
        probe_task("basket_lift", "arx", scene=hard)


def test_grasp_report_gives_the_side_of_the_target_a_hand_closes_on() -> None:
    """A hand that closes 10 cm on the +x side of a target that moved away in -x reads as +100 mm (and
    |x| 100), not only as a distance; a robot that never closed reads nan rather than a number."""
    from chorus.eval.probes import GraspReport, RobotGrasps

    offsets = ([0.10, -0.02, 0.001], [0.09, 0.03, 0.0], [0.11, -0.01, 0.0])  # m, hand - target
    closes = [(t, np.array(o)) for t, o in zip((9.0, 9.5, 10.0), offsets, strict=True)]
    robots = {"kinova": RobotGrasps("kinova_grasped", 1, closes), "yam": RobotGrasps("yam_held")}
    report = GraspReport(3, robots, [0.5, 0, 0], [])
    kinova, yam, success = report.lines()
    assert "first close at 9.5 s" in kinova and "x +100 (|x| 100)" in kinova and "y -10 (|y| 20)" in kinova
    assert "kinova_grasped 1/3" in kinova and "over 3 closes" in kinova
    assert "x +nan" in yam and "over 0 closes" in yam
    assert success == "success 0/3; mean half-credit score 0.17"
    report.events = {"on_mat": 1, "arx_grasped": 2}  # the task's events, sorted, before the success line
    assert report.lines()[-2:] == ["events: arx_grasped 2/3, on_mat 1/3", success]


def test_grasp_report_counts_first_closes_that_came_before_their_cue() -> None:
    """A close 2 s before its cue, one 0.5 s after it and one in an episode whose cue never came: two of
    the three came before the cue, and the median lead is taken over the two episodes that had both; when
    the cue came is a median over every episode it came in, closed or not (a held-back teammate's cue
    moves it)."""
    from chorus.eval.probes import GraspReport, RobotGrasps

    closes = [(t, np.zeros(3)) for t in (7.0, 12.0, 8.0)]
    # (first close, cue) per episode; a fourth: the cue came (13 s), the robot never closed
    episodes = [(7.0, 9.0), (12.0, 11.5), (8.0, None), (None, 13.0)]
    rows = [{"first_close_s": c, "cue_s": q} for c, q in episodes]
    kinova = RobotGrasps("kinova_grasped", 1, closes, cue="book_presented", rows=rows)
    lines = GraspReport(4, {"kinova": kinova}, [0.0, 1.0, 0.0, 0.0], []).lines()
    assert lines[1] == (
        "kinova: first close before its cue book_presented in 2 of 3 closes (1 where the cue never came); "
        "close - cue -0.8 s (median over the 2 with both); the cue came at 11.5 s (median over the 3 of 4 "
        "episodes where it came)"
    )
    assert RobotGrasps("kinova_grasped", 0, closes).cue_line("kinova") is None  # no cue asked for, no line


def test_follow_line_tells_a_hand_that_follows_its_target_from_one_that_closes_at_one_place() -> None:
    """Targets spread over 20 cm in x and 10 cm in y. A hand that closes 3 cm past each target in x and
    at one y whatever the scene reads slope 1 in x and 0 in y; an axis whose targets barely move says so
    rather than give a slope; fewer than 3 closes give no line."""
    from chorus.eval.probes import RobotGrasps

    xs, ys = [-100.0, 0.0, 50.0, 100.0], [-50.0, 50.0, 0.0, 20.0]  # mm, the targets
    rows = [
        {"target_mm": [x, y, 300.0], "hand_minus_target_mm": [30.0, 40.0 - y, 5.0]} for x, y in zip(xs, ys, strict=True)
    ]
    rows.append({"target_mm": None, "hand_minus_target_mm": None})  # an episode that never closed
    line = RobotGrasps("pulled", 0, rows=rows).follow_line("kinova")
    assert line is not None and "slope x 1.00 (targets 74 mm sd), y 0.00 (targets 36 mm sd) over 4 closes" in line
    still = [{"target_mm": [x, 7.0, 300.0], "hand_minus_target_mm": [0.0, 0.0, 0.0]} for x in xs]
    assert "y n/a (targets within 0 mm sd)" in RobotGrasps("pulled", 0, rows=still).follow_line("kinova")
    assert RobotGrasps("pulled", 0, rows=rows[:2]).follow_line("kinova") is None


def test_held_line_counts_what_the_fingers_touched_after_each_first_close() -> None:
    """Two closes on the case, one on the case and a teammate's finger together, one on nothing; an episode
    without a close or that ended within the second does not count."""
    from chorus.eval.probes import RobotGrasps

    held = [["tape_case"], [], ["tape_case", "yam/finger_l"], ["tape_case"], None]
    line = RobotGrasps("pulled", 0, rows=[{"held_after_close": h} for h in held]).held_line("kinova")
    assert line == (
        "kinova: 1 s after its first close both fingers touch tape_case 2, nothing 1, tape_case + yam/finger_l 1 "
        "(of 4 closes)"
    )
    assert RobotGrasps("pulled", 0, rows=[{"held_after_close": None}]).held_line("kinova") is None


def test_close_cue_is_checked_against_the_tasks_cues_and_brings_its_prerequisite() -> None:
    """A cue that counts only after another (basket_lift's put-down after the carry) is timed from that
    one on; a cue without one is timed from the start; a robot the policy does not drive is refused."""
    from chorus.errors import ChorusError
    from chorus.eval.probes import check_close_cue

    assert check_close_cue("basket_lift", ["arx", "kinova"], ("kinova", "basket_down")).after == "basket_over_mat"
    assert check_close_cue("basket_lift", ["arx", "kinova"], ("kinova", "arx_holds")).after is None
    with pytest.raises(ChorusError, match="'arx' is not a robot the policy drives here"):
        check_close_cue("basket_lift", ["kinova"], ("arx", "kinova_holds"))


def test_cue_watch_fires_each_cue_once_and_a_put_down_only_after_its_carry() -> None:
    """An event that already holds before its prerequisite does not fire; it fires on the first tick it
    holds after the prerequisite has, and only once."""
    from chorus.sim.cue import Cue, CueWatch

    down = Cue("kinova", "basket_down", (), after="basket_over_mat")
    up = Cue("kinova", "basket_up", ())

    class Events:  # which events hold at the current tick
        def __init__(self) -> None:
            self.now: set[str] = set()

        def cue_event(self, _world, event: str) -> bool:
            return event in self.now

    task, watch = Events(), CueWatch([down, up])
    for t, now in (
        (0.0, {"basket_down"}),
        (1.0, {"basket_up", "basket_over_mat"}),
        (2.0, {"basket_down", "basket_up"}),
    ):
        task.now = now
        fired = watch.update(task, None, t)
        assert fired == {0.0: [], 1.0: [up], 2.0: [down]}[t]
    assert watch.fired == {up: 1.0, down: 2.0}


def test_eval_grasps_reports_closes_and_traces_hands_and_bases(checkpoint_sim: Path, monkeypatch, capsys) -> None:
    """`chorus eval grasps`: one line per robot with its grasp event (the task's own) out of the episodes,
    the success line, and a trace whose every row has each robot's hand offset, gripper command and base
    travel; a bad setting is a one-line error."""
    from chorus.sim.tasks.basket_lift import BasketLift

    monkeypatch.setattr(BasketLift, "horizon_s", 2.0)
    args = ["eval", "grasps", str(checkpoint_sim), "basket_lift", "--episodes", "1", "--seed", "7", "--trace"]
    assert main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("t (s)"))
    assert "[base dx dy]" in lines[head]
    rows = [ln for ln in lines[head + 1 :] if ln[:5].strip().replace(".", "").isdigit()]
    assert len(rows) == 4  # 0, 0.5, 1.0, 1.5 s (the last tick is before 2 s)
    assert all(ln.count("[") == 2 for ln in rows)  # a base column per robot
    assert rows[0].count("[  +0   +0]") == 2  # no robot has moved at the first tick
    assert any(ln.startswith(f"arx: {BasketLift.grasp_events['arx']} ") and "/1;" in ln for ln in lines)
    assert any(ln.startswith(f"kinova: {BasketLift.grasp_events['kinova']} ") for ln in lines)
    assert any(ln.startswith("success ") and "/1;" in ln for ln in lines)
    assert main(["eval", "grasps", str(checkpoint_sim), "basket_lift", "--gripper-open-below", "1.5"]) == 2
    assert "fraction in [0, 1)" in capsys.readouterr().err


def test_eval_grasps_times_first_closes_against_a_declared_cue(
    checkpoint_sim: Path, monkeypatch, capsys, tmp_path: Path
) -> None:
    """`--close-cue ROBOT EVENT`: the robot's line is followed by how many of its first closes came before
    that cue's event, read from the world each tick, and `--out` has every episode's first close and cue
    time, agreeing with the lines; a cue the task does not declare for that robot, or a robot the policy
    does not drive, is a one-line error naming the ones it has."""
    import json

    from chorus.sim.tasks.basket_lift import BasketLift

    monkeypatch.setattr(BasketLift, "horizon_s", 2.0)
    ckpt = str(checkpoint_sim)
    args = [
        "eval",
        "grasps",
        ckpt,
        "basket_lift",
        "--episodes",
        "2",
        "--seed",
        "7",
        "--close-cue",
        "kinova",
        "arx_holds",
        "--distractor-share",
        "0",
        "--out",
        str(tmp_path / "g.json"),
    ]
    assert main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    i = next(i for i, ln in enumerate(lines) if ln.startswith("kinova: "))
    assert lines[i + 1].startswith("kinova: first close before its cue arx_holds in ")
    assert lines[i + 1].endswith(" of 2 episodes where it came)")  # the cue's time is read in every episode
    got = json.loads((tmp_path / "g.json").read_text())
    rows = got["robots"]["kinova"]["episodes"]
    assert [r["scene"] for r in rows] == [7, 8] and len(got["scores"]) == 2
    assert got["robots"]["kinova"]["cue"] == "arx_holds" and got["robots"]["arx"]["cue"] is None
    closes = [r["first_close_s"] for r in rows if r["first_close_s"] is not None]
    assert f"over {len(closes)} closes" in lines[i]
    # every outcome event of the task is counted over the episodes, the grasp events agreeing with the rows
    assert set(got["events"]) >= set(BasketLift.grasp_events.values()) | {"on_mat"}
    for robot, event in BasketLift.grasp_events.items():
        assert (
            got["events"][event]
            == got["robots"][robot]["grasped"]
            == sum(r["grasped"] for r in got["robots"][robot]["episodes"])
        )
    events = next(ln for ln in lines if ln.startswith("events: "))
    assert all(f"{e} {n}/2" in events for e, n in got["events"].items())
    assert sum(r["grasped"] for r in rows) == got["robots"]["kinova"]["grasped"]
    assert all((r["first_close_s"] is None) == (r["hand_minus_target_mm"] is None) for r in rows)
    assert all((r["first_close_s"] is None) == (r["target_mm"] is None) for r in rows)
    assert all(r["held_after_close"] is None for r in rows if r["first_close_s"] is None)
    assert not any("before its cue" in ln for ln in lines if ln.startswith("arx"))  # only the robot asked for
    assert main(["eval", "grasps", ckpt, "basket_lift", "--close-cue", "kinova", "arx_hold"]) == 2
    err = capsys.readouterr().err
    assert "declares no cue 'arx_hold' for kinova" in err and "arx_holds" in err
    assert main(["eval", "grasps", ckpt, "basket_lift", "--close-cue", "yam", "arx_holds"]) == 2
    assert "'yam' is not a robot the policy drives here (arx, kinova)" in capsys.readouterr().err


def test_paired_slope_tells_a_robot_that_waits_from_one_that_keeps_its_time() -> None:
    """Closes that come 2 s after the cue whatever it does move with it (slope 1), closes at a fixed time
    do not (0), a close that moves half as far reads 0.5; a scene seen in one run carries nothing, and a
    cue that never moved gives NaN rather than a number."""
    from chorus.eval.holdback import paired_slope, slope_interval

    cues = [(9.0, 12.0, 15.0), (8.0, 11.0, 14.0), (10.0, 13.0, 16.0)]
    waits = [[(q, q + 2.0 + 0.1 * i) for q in c] for i, c in enumerate(cues)]
    fixed = [[(q, 9.5 + i) for q in c] for i, c in enumerate(cues)]
    half = [[(q, 0.5 * q + i) for q in c] for i, c in enumerate(cues)]
    assert paired_slope(waits) == pytest.approx(1.0) and paired_slope(fixed) == pytest.approx(0.0)
    assert paired_slope([*half, [(9.0, 30.0)]]) == pytest.approx(0.5)  # the one-run scene is left out
    assert np.isnan(paired_slope([[(9.0, 10.0), (9.0, 12.0)]]))
    lo, hi = slope_interval(half)
    assert lo == pytest.approx(0.5) and hi == pytest.approx(0.5)  # every resample has the same slope


def test_hold_back_report_lines_from_constructed_runs() -> None:
    """One line per delay with the robot's grasps and cue line, then the slope over the scenes that had a
    close and the cue in two or more runs."""
    from chorus.eval.holdback import HoldBackReport
    from chorus.eval.probes import GraspReport, RobotGrasps

    def run(cues: list[float], closes: list[float | None]) -> GraspReport:
        both = enumerate(zip(cues, closes, strict=True))
        rows = [{"scene": 5000 + i, "distractors": False, "cue_s": q, "first_close_s": c} for i, (q, c) in both]
        g = RobotGrasps("kinova_grasped", 1, [(c, np.zeros(3)) for c in closes if c is not None],
                        cue="book_presented", rows=rows)  # fmt: skip
        return GraspReport(2, {"kinova": g}, [1.0, 0.0], [])

    rep = HoldBackReport("kinova", "book_presented", "yam", [0.0, 3.0],
                         [run([9.0, 8.0], [12.0, None]), run([12.0, 11.0], [13.5, 10.0])])  # fmt: skip
    lines = rep.lines()
    assert lines[0].startswith("yam held back 0 s: kinova_grasped 1/2, success 1/2; kinova: first close before")
    assert lines[1].startswith("yam held back 3 s: ")
    assert lines[2].startswith("kinova: its first close moves with book_presented by +0.50 s a second")
    assert "over 1 scenes" in lines[2]  # scene 5001 closed in one run only
    assert rep.to_json()["slope"] == pytest.approx(0.5) and len(rep.to_json()["runs"]) == 2
    for r in rep.runs:  # a cluttered scene that shares the clean one's seed is a scene of its own
        r.robots["kinova"].rows[1].update(scene=5000, distractors=True)
    assert len(rep.scenes()) == 2


def test_eval_grasps_holds_a_scripted_teammate_back(checkpoint_sim: Path, monkeypatch, capsys, tmp_path: Path) -> None:
    """`--hold-back arx --hold-back-s 0 1`: the same scene rolled out once per delay with the scripted
    ARX's start held back by it (on top of a start delay the flags give), a line per delay, the slope line
    and the JSON; misuse is a one-line error."""
    import json

    from chorus.eval import holdback
    from chorus.sim.tasks.basket_lift import BasketLift

    monkeypatch.setattr(BasketLift, "horizon_s", 2.0)
    asked: list[tuple[dict, int]] = []
    real = holdback.grasps

    def spy(ckpt, task, settings, **kw):
        asked.append((dict(settings.start_delay_s), settings.seed))
        return real(ckpt, task, settings, **kw)

    monkeypatch.setattr(holdback, "grasps", spy)
    ckpt = str(checkpoint_sim)
    base = ["eval", "grasps", ckpt, "basket_lift", "--episodes", "1", "--seed", "7", "--scripted", "arx"]
    args = [*base, "--close-cue", "kinova", "arx_holds", "--hold-back", "arx", "--hold-back-s", "0", "1"]
    args += ["--start-delay-s", "arx", "0.5"]
    assert main([*args, "--out", str(tmp_path / "h.json")]) == 0
    lines = capsys.readouterr().out.splitlines()
    held = [ln for ln in lines if " held back " in ln]
    assert [ln.split(":")[0] for ln in held] == ["arx held back 0 s", "arx held back 1 s"]
    assert any(ln.startswith("kinova: its first close moves with arx_holds by ") for ln in lines)
    got = json.loads((tmp_path / "h.json").read_text())
    assert got["delays_s"] == [0.0, 1.0] and got["teammate"] == "arx" and len(got["runs"]) == 2
    assert asked == [({"arx": 0.5}, 7), ({"arx": 1.5}, 7)]
    for bad, msg in (
        ([*base, "--hold-back", "arx"], "--hold-back needs --close-cue"),
        ([*base, "--close-cue", "kinova", "arx_holds", "--hold-back", "kinova"], "is the robot whose close is timed"),
        ([*base, "--close-cue", "kinova", "arx_holds", "--hold-back", "arx", "--hold-back-s", "3"], "two or more"),
        ([*base, "--close-cue", "kinova", "arx_holds", "--hold-back", "yam"], "not a robot of task 'basket_lift'"),
        ([*base, "--close-cue", "kinova", "arx_holds", "--hold-back", "arx", "--trace"], "without --hold-back"),
    ):
        assert main(bad) == 2, bad
        assert msg in capsys.readouterr().err
