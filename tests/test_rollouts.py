"""Rollouts against a served policy: a decentralized team end to end, in real time, with the gripper dead
band, real-time chunking, late starts (a policy's and a scripted teammate's) and a blind robot."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from chorus_client import PolicyClient

from chorus.cli import main
from chorus.policy import Policy
from chorus.runtime.settings import EvalSettings
from chorus.serving.server import PolicyServer

# (checkpoint_sim: tests/conftest.py)


def test_decentralized_rollout_end_to_end(tmp_path: Path, capsys, checkpoint_sim: Path) -> None:
    """The checkpoint played through the server and the client package, every robot with its own
    client, clock and injected latency."""
    out, video = tmp_path / "res.json", tmp_path / "r.mp4"
    code = main(["rollout", str(checkpoint_sim), "basket_lift", "--episodes", "1", "--network-ms", "kinova", "250",
                 "--out", str(out), "--video", str(video)])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    res = json.loads(out.read_text())
    ep = res["episodes"][0]
    assert set(ep["robots"]) == {"arx", "kinova"} and res["mean_score"] == ep["score"]
    for name, s in ep["robots"].items():
        assert s["errors"] == 0 and s["requests"] > 10 and s["chunks"] >= s["requests"] - 1, (name, s)
    # 50 ms of inference = 1 tick at 10 Hz; the Kinova's extra 250 ms make it 3 ticks, in simulated time.
    assert ep["robots"]["arx"]["median_latency_ticks"] == 1 and ep["robots"]["kinova"]["median_latency_ticks"] == 3
    assert video.stat().st_size > 10_000


def test_realtime_rollout_keeps_wall_clock_pace(tmp_path: Path, checkpoint_sim: Path, monkeypatch) -> None:
    from chorus.runtime.rollout import run_rollout
    from chorus.sim.tasks.basket_lift import BasketLift

    monkeypatch.setattr(BasketLift, "horizon_s", 2.0)
    srv = PolicyServer(Policy.load(checkpoint_sim), port=0)
    port = srv.start_in_thread()
    try:
        t = time.perf_counter()
        rep = run_rollout("basket_lift", lambda r: PolicyClient("127.0.0.1", port, robot=r),
                          EvalSettings(realtime=True), seed=5)  # fmt: skip
        wall = time.perf_counter() - t
    finally:
        srv.stop()
    assert wall >= 1.9  # the simulation never ran ahead of the wall clock (its last tick is at 1.9 s)
    assert all(s["requests"] >= 1 and s["chunks"] >= 1 for s in rep.robots.values()), rep.robots


def test_rollout_gripper_dead_band_reaches_the_robots(checkpoint_sim: Path, monkeypatch) -> None:
    """``gripper_open_below`` travels from the rollout to every robot's executor: the grippers the
    simulator is told to drive are fully open or at least half closed, never in between."""
    from chorus.runtime.rollout import run_rollout
    from chorus.sim.tasks.basket_lift import BasketLift

    monkeypatch.setattr(BasketLift, "horizon_s", 3.0)
    srv = PolicyServer(Policy.load(checkpoint_sim), port=0)
    port = srv.start_in_thread()

    def grippers(open_below: float) -> np.ndarray:
        seen: list[float] = []

        def sink(team, _views, _t) -> None:
            seen.extend(float(team.world.targets[r][3]) for r in ("arx", "kinova"))

        run_rollout("basket_lift", lambda r: PolicyClient("127.0.0.1", port, robot=r),
                    EvalSettings(gripper_open_below=open_below), seed=5, frame_sink=sink)  # fmt: skip
        return np.array(seen)

    try:
        free, banded = grippers(0.0), grippers(0.5)
    finally:
        srv.stop()
    between = lambda g: (g > 1e-6) & (g < 0.5)  # noqa: E731
    assert between(free).any()  # the barely trained policy's grippers do sit part-way closed
    assert not between(banded).any() and len(banded) == len(free)


def test_rollout_with_real_time_chunking_and_a_late_start(checkpoint_sim: Path, monkeypatch) -> None:
    """``stitch="rtc"`` reaches every executor (its queries carry the running chunk, the server answers
    them) and the boundary jumps are measured; a robot that starts late gets no command until then."""
    from chorus.runtime.rollout import run_rollout
    from chorus.sim.tasks.basket_lift import BasketLift
    from chorus.sim.team import RobotHandle

    monkeypatch.setattr(BasketLift, "horizon_s", 4.0)
    first: dict[str, float] = {}
    act = RobotHandle.act

    def recording(self, action) -> None:
        first.setdefault(self.name, self.now())
        act(self, action)

    monkeypatch.setattr(RobotHandle, "act", recording)
    srv = PolicyServer(Policy.load(checkpoint_sim), port=0)
    port = srv.start_in_thread()
    try:
        settings = EvalSettings(stitch="rtc", execution_s=1.0, start_delay_s={"kinova": 1.5})
        rep = run_rollout("basket_lift", lambda r: PolicyClient("127.0.0.1", port, robot=r), settings, seed=5)
    finally:
        srv.stop()
    for name, s in rep.robots.items():
        assert s["errors"] == 0 and s["chunks"] >= 2 and len(s["switch_jump"]) == s["chunks"] - 1, (name, s)
    assert first["arx"] < 0.2 and first["kinova"] >= 1.5 - 1e-6, first


def test_a_late_scripted_teammate_holds_until_its_start(checkpoint_sim: Path, monkeypatch) -> None:
    """``start_delay_s`` holds a scripted robot too (a teammate held back, for the perturbation protocol):
    its operator sends nothing before the delay, then drives it, while the policy's robot starts at once."""
    from chorus.runtime.rollout import run_rollout
    from chorus.sim.tasks.basket_lift import BasketLift
    from chorus.sim.team import RobotHandle

    monkeypatch.setattr(BasketLift, "horizon_s", 3.0)
    sent: dict[str, list[tuple[float, np.ndarray]]] = {"arx": [], "kinova": []}
    act = RobotHandle.act

    def recording(self, action) -> None:
        sent[self.name].append((self.now(), np.array(action, copy=True)))
        act(self, action)

    monkeypatch.setattr(RobotHandle, "act", recording)
    srv = PolicyServer(Policy.load(checkpoint_sim), port=0)
    port = srv.start_in_thread()
    try:
        settings = EvalSettings(scripted=("arx",), start_delay_s={"arx": 1.5})
        rep = run_rollout("basket_lift", lambda r: PolicyClient("127.0.0.1", port, robot=r), settings, seed=5)
    finally:
        srv.stop()
    assert set(rep.robots) == {"kinova"} and rep.robots["kinova"]["errors"] == 0
    assert sent["kinova"][0][0] < 0.2 and sent["arx"][0][0] >= 1.5 - 1e-6, (sent["kinova"][0][0], sent["arx"][0][0])
    arx = np.stack([a for _, a in sent["arx"]])
    assert np.abs(arx - arx[0]).max() > 1e-3  # the operator drives it once it starts


def test_a_blind_robot_queries_with_its_cameras_zeroed_and_its_teammate_sees(checkpoint_sim: Path, monkeypatch) -> None:
    """``blind`` blanks one robot's cameras in every query its policy gets, in closed loop; its state and
    its teammate's views are as they are. Misuse is a one-line error."""
    from chorus.errors import ChorusError
    from chorus.runtime.rollout import run_rollout
    from chorus.sim.tasks.basket_lift import BasketLift

    monkeypatch.setattr(BasketLift, "horizon_s", 1.0)
    seen: dict[str, list[dict]] = {"arx": [], "kinova": []}
    infer = PolicyClient.infer

    def spy(self, obs):
        seen[self.robot].append(obs)
        return infer(self, obs)

    monkeypatch.setattr(PolicyClient, "infer", spy)
    srv = PolicyServer(Policy.load(checkpoint_sim), port=0)
    port = srv.start_in_thread()
    try:
        connect = lambda r: PolicyClient("127.0.0.1", port, robot=r)  # noqa: E731
        rep = run_rollout("basket_lift", connect, EvalSettings(blind=("kinova",)), seed=5)
        assert rep.robots["kinova"]["errors"] == 0 and rep.robots["arx"]["errors"] == 0
        with pytest.raises(ChorusError, match="scripted operators do not look"):
            run_rollout("basket_lift", connect, EvalSettings(blind=("arx",), scripted=("arx",)), seed=5)
        with pytest.raises(ChorusError, match="drives only"):
            run_rollout("basket_lift", connect, EvalSettings(blind=("yam",)), seed=5)
    finally:
        srv.stop()
    assert seen["kinova"] and seen["arx"]
    for obs in seen["kinova"]:
        assert obs["images"] and all(not np.any(img) for img in obs["images"].values())
    assert all(any(np.any(img) for img in obs["images"].values()) for obs in seen["arx"])
    states = np.stack([o["state"] for o in seen["kinova"]])
    assert np.abs(states - states[0]).max() > 1e-4  # its state still moves with it
