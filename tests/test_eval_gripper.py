"""`chorus eval gripper` on a policy whose gripper rule is known, and through a real rollout.

The stand-in holds a closed gripper only while its wrist orientation sits within 4 thousandths of the
training mean (the shortcut a scripted operator's still wrist teaches), and closes an open one only when
its cameras are bright. The probe must pin each side's decisions on exactly that input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chorus.cli import main
from chorus.errors import ChorusError
from chorus.eval.gripper import CAMERAS, Recording, attribute, flips
from chorus.policy import Query
from chorus.sim.tasks import get_task

SPEC = next(p for p in get_task("handover").robots() if p.name == "kinova").spec
NAMES = SPEC.state_names
ROT = [i for i, d in enumerate(SPEC.state) if d.group == "ee_rot"]
GRIP = NAMES.index("gripper")
MEAN = np.linspace(0.1, 0.5, SPEC.state_dim).astype(np.float32)
MEAN[GRIP] = 0.2  # the demonstrations' gripper is open most of the time
H = 25  # chunk length; the window below is its first 10 actions


def rule(robot: str, obs: dict) -> np.ndarray:
    state = np.asarray(obs["state"], np.float32)
    bright = np.mean([v.mean() for v in obs["images"].values()]) > 100
    chunk = np.zeros((H, SPEC.action_dim), np.float32)  # (H, D)
    if state[GRIP] >= 0.5:  # closed: let go once the wrist is off its demonstrated orientation
        chunk[:, GRIP] = 0.0 if np.abs(state[ROT] - MEAN[ROT]).max() > 4e-3 else 1.0
    else:  # open: close on what the cameras show
        chunk[:, GRIP] = 1.0 if bright else 0.0
    return chunk


def obs(grip: float, rot_off: float = 0.0, bright: bool = False) -> dict:
    state = MEAN.copy()
    state[GRIP] = grip
    state[ROT] += rot_off
    fill = 200 if bright else 20
    return {"images": {c.name: np.full((c.height, c.width, 3), fill, np.uint8) for c in SPEC.cameras}, "state": state}


def test_the_probe_pins_a_release_on_the_wrist_and_a_close_on_the_cameras() -> None:
    queries = (
        [obs(0.64, rot_off=8e-3) for _ in range(4)]  # closed, wrist off: the policy opens
        + [obs(0.64) for _ in range(2)]  # closed, wrist on: holds
        + [obs(0.0, bright=True) for _ in range(3)]  # open, bright: closes
        + [obs(0.0) for _ in range(2)]  # open, dark: stays open
    )
    served = [(q, rule("kinova", q)) for q in queries]
    served[0] = (served[0][0], np.ones((H, SPEC.action_dim), np.float32))  # one answer the replay disagrees with
    closed, open_ = attribute(rule, "kinova", SPEC, MEAN, served, window=10, closed_above=0.5, open_below=0.5)

    assert (closed.queries, closed.flips, closed.agree) == (6, 4, 5)
    assert closed.stops == {"base": 0, "ee_pos": 0, "ee_rot": 4, "gripper": 0, CAMERAS: 0}
    # the gripper set to its mean (0.2, open) sends every closed query down the open rule: the dark
    # cameras keep it open, so the two holds become openings
    assert closed.starts == {"base": 0, "ee_pos": 0, "ee_rot": 0, "gripper": 2, CAMERAS: 0}
    assert (open_.queries, open_.flips, open_.agree) == (5, 3, 5)
    assert open_.stops == {"base": 0, "ee_pos": 0, "ee_rot": 0, "gripper": 0, CAMERAS: 3}
    assert open_.starts == dict.fromkeys(open_.starts, 0)


def test_a_decision_is_read_from_the_executed_window_only() -> None:
    chunk = np.ones((H, SPEC.action_dim), np.float32)
    chunk[12:, GRIP] = 0.0  # opens after the window
    assert not flips(chunk, True, GRIP, 10, 0.5)
    assert flips(chunk, True, GRIP, 13, 0.5)
    assert flips(np.zeros_like(chunk) + 0.5, False, GRIP, 10, 0.5)  # at the band counts as closing
    assert not flips(np.zeros_like(chunk) + 0.49, False, GRIP, 10, 0.5)


def test_the_state_reset_works_on_stacked_observations() -> None:
    """A query with a history ((n, state_dim) states) is judged on its newest state and reset everywhere."""
    seen: list[np.ndarray] = []

    def spy(robot: str, o: dict) -> np.ndarray:
        seen.append(np.asarray(o["state"]))
        return rule(robot, {**o, "state": np.asarray(o["state"])[-1]})

    q = obs(0.64, rot_off=8e-3)
    stacked = {**q, "state": np.stack([MEAN, q["state"]])}
    (closed, _) = attribute(spy, "kinova", SPEC, MEAN, [(stacked, rule("kinova", q))], window=10,
                            closed_above=0.5, open_below=0.5)  # fmt: skip
    assert closed.queries == 1 and closed.stops["ee_rot"] == 1
    reset = next(s for s in seen[1:] if np.allclose(s[:, ROT], MEAN[ROT]))
    assert reset.shape == (2, SPEC.state_dim) and np.all(reset[1, GRIP] == 0.64)


def test_recording_keeps_copies_of_one_robots_queries_only() -> None:
    class Two:
        def __init__(self) -> None:
            self.robots = {"kinova": None, "yam": None}

        def infer_batch(self, queries, **kw):
            return [np.zeros((H, 2), np.float32) for _ in queries]

    rec = Recording(Two(), "kinova")
    q = obs(0.64)
    rec.infer_batch([Query("yam", q), Query("kinova", q)])
    q["state"][0] = 99.0  # the caller reuses its buffer
    assert len(rec.recorded) == 1 and rec.recorded[0][0]["state"][0] != 99.0
    with pytest.raises(ChorusError, match="knows no robot 'arx'"):
        Recording(Two(), "arx")


def test_eval_gripper_records_every_query_of_a_rollout_and_replays_it(
    checkpoint_sim: Path, monkeypatch, capsys, tmp_path: Path
) -> None:
    """Through the server and the robot-side clients: every query the Kinova sent is recorded, and at the
    deterministic noise scale the replay of each as sent decides as the served answer did."""
    import json

    from chorus.sim.tasks.basket_lift import BasketLift

    monkeypatch.setattr(BasketLift, "horizon_s", 6.0)
    out = tmp_path / "g.json"
    args = ["eval", "gripper", str(checkpoint_sim), "basket_lift", "kinova", "--episodes", "1", "--seed", "7",
            "--closed-above", "0.0001", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    rep = json.loads(out.read_text())
    n = sum(s["queries"] for s in rep["sides"])
    assert n == rep["requests"] > 2 and lines[0].startswith(f"kinova: {n} queries recorded of {n} sent")
    assert all(s["agree"] == s["queries"] for s in rep["sides"])
    assert len(rep["readings"]) == 10 and sum(rep["readings"]) == n
    assert set(rep["changes"]) == {"base", "ee_pos", "ee_rot", "gripper", CAMERAS}
    rows = [ln.split("  stops")[0].strip() for ln in lines if "  stops " in ln]
    labels = [f"{g} at its training mean" for g in ("base", "ee_pos", "ee_rot", "gripper")] + ["every camera blanked"]
    assert rows == labels * sum(1 for s in rep["sides"] if s["queries"])  # a row per change for each asked side
    assert main(["eval", "gripper", str(checkpoint_sim), "basket_lift", "yam"]) == 2
    assert "has no robot 'yam'" in capsys.readouterr().err
    assert main(["eval", "gripper", str(checkpoint_sim), "basket_lift", "kinova", "--closed-above", "2"]) == 2
    assert "--closed-above" in capsys.readouterr().err


def test_eval_gripper_asks_a_diffusion_policy_with_its_state_history(checkpoint_sim: Path, tmp_path: Path) -> None:
    """A diffusion policy's queries stack two observations; the probe records and asks them again, and
    resets the state group on both (its training statistics travel with the checkpoint)."""
    from chorus.baselines.diffusion.train import DiffusionTrainConfig, train_diffusion
    from chorus.eval import gripper
    from chorus.eval.gripper import gripper_probe
    from chorus.runtime.settings import EvalSettings
    from chorus.sim.tasks.basket_lift import BasketLift

    team = checkpoint_sim.parents[2] / "team"  # the fixture's two basket-lift demos (32 px)
    cfg = DiffusionTrainConfig(steps=1, batch_size=2, image_size=16, horizon=16, warmup_steps=1)
    ckpt = train_diffusion(team, "kinova", tmp_path / "kinova", cfg)
    shapes: set[tuple[int, ...]] = set()

    def spy(infer, robot, spec, mean, recorded, **kw):
        shapes.update(np.shape(o["state"]) for o, _ in recorded)
        return attribute(infer, robot, spec, mean, recorded, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(BasketLift, "horizon_s", 4.0)
        mp.setattr(gripper, "attribute", spy)
        rep = gripper_probe(ckpt, "basket_lift", "kinova", EvalSettings(episodes=1, seed=7, scripted=("arx",)))
    assert shapes == {(2, SPEC.state_dim)}  # every query carried the last two states
    n = sum(s.queries for s in rep.sides)
    assert n == rep.requests > 1 and all(s.agree == s.queries for s in rep.sides)
    assert set(rep.changes) == {"base", "ee_pos", "ee_rot", "gripper", CAMERAS}
