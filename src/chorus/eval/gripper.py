"""What decides a robot's gripper, behind `chorus eval gripper`.

A behaviour-cloned policy can learn *when* to close or let go from a cue that only correlates with it in
the demonstrations (causal confusion, de Haan et al. 2019): a scripted operator holds its wrist still to
a few thousandths while it holds an object, so "the wrist is exactly at its demonstrated orientation"
predicts "keep holding" perfectly, and in closed loop, where the wrist is a little off, the policy lets go.

The probe finds such a cue. It rolls the policy out and records every query one robot makes, splits them
by what the robot's own state says of its gripper (closed: the reading at or above ``closed_above``), and
asks each again, deterministically paired (the same torch seed), as it was and with one thing changed:
each state group (base, ee_pos, ee_rot, gripper, ...) set to its training mean, or every camera blanked.
A query *flips* when its chunk moves the gripper to the other side of the dead band within the part of
the chunk the robot executes (the task's execution window). Per change it reports how many flips the
change stops and how many non-flips it starts: a group whose reset stops nearly every opening of a closed
gripper, while the cameras stop none, is what the policy lets go on.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chorus.errors import ChorusError
from chorus.policy import Query
from chorus.runtime.deployment import DECENTRALIZED, blank_cameras
from chorus.runtime.settings import EvalSettings

CAMERAS = "cameras"  # the variant that blanks every camera
SIDES = ("closed", "open")


@dataclass
class Side:
    """The queries made on one side of the gripper, and what changes their decisions."""

    side: str  # "closed" (the reading >= closed_above) or "open"
    queries: int = 0
    flips: int = 0  # replayed as sent: how many plan the other side within the window
    agree: int = 0  # replayed decisions equal to the served ones (noise scale 0 replays exactly)
    stops: dict[str, int] = field(default_factory=dict)  # change -> flips it turns into holds
    starts: dict[str, int] = field(default_factory=dict)  # change -> non-flips it turns into flips


@dataclass
class GripperReport:
    robot: str
    episodes: int
    window_s: float  # the executed part of a chunk the decision is read from
    closed_above: float
    open_below: float
    changes: dict[str, list[str]]  # change -> the state dims it resets ([] for the cameras)
    sides: list[Side]
    scores: list[float] = field(default_factory=list)
    requests: int = 0  # the robot's queries as its clients counted them (every one of them is recorded)
    #: the queries' gripper readings in tenths of the range ([0, 0.1), ..., [0.9, 1]): where the closed
    #: side starts is the robot's and the object's (a YAM reads 0.4-0.55 on a tape case or a book, a
    #: half-open approach 0.3-0.4), so --closed-above belongs in the gap between the modes
    readings: list[int] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def lines(self) -> list[str]:
        out = [
            f"{self.robot}: {sum(s.queries for s in self.sides)} queries recorded of {self.requests} sent over "
            f"{self.episodes} episode{'s' if self.episodes != 1 else ''} "
            f"(success {sum(1 for s in self.scores if s >= 1.0)}/{self.episodes}); a decision is read from "
            f"the first {self.window_s:.2f} s of each chunk, the gripper's side from the dead band {self.open_below}"
        ]
        if self.readings:
            out.append("gripper readings of the queries, by tenths of the range: " + " ".join(map(str, self.readings)))
        width = max(len(self._label(c)) for c in self.changes)
        for s in self.sides:
            verb = "plan an opening" if s.side == "closed" else "plan a close"
            reading = f">= {self.closed_above}" if s.side == "closed" else f"< {self.closed_above}"
            out.append(
                f"gripper {s.side} (reading {reading}): {s.queries} queries, {s.flips} {verb} "
                f"(replayed as sent; {s.agree} of {s.queries} as served)"
            )
            if not s.queries:
                continue
            holds = s.queries - s.flips
            for c in self.changes:
                label = f"{self._label(c):<{width}}"
                out.append(f"  {label}  stops {s.stops[c]:>4} of {s.flips:<4} starts {s.starts[c]:>4} of {holds}")
        return out

    def _label(self, change: str) -> str:
        return "every camera blanked" if change == CAMERAS else f"{change} at its training mean"


def state_groups(spec: Any) -> dict[str, list[int]]:
    """``{group: indices of its state dims}``, in the state's order."""
    groups: dict[str, list[int]] = {}
    for i, d in enumerate(spec.state):
        groups.setdefault(d.group, []).append(i)
    return groups


def changes_of(spec: Any, state_mean: np.ndarray) -> dict[str, Callable[[dict], dict]]:
    """``{change: f(obs) -> obs}``: one per state group of ``spec`` (its dims set to ``state_mean``), and
    the cameras blanked. Observations may stack a history on a leading axis."""
    out: dict[str, Callable[[dict], dict]] = {}
    for g, idx in state_groups(spec).items():

        def reset(obs: dict, idx=idx) -> dict:
            state = np.array(obs["state"], np.float32, copy=True)
            state[..., idx] = state_mean[idx]
            return {**obs, "state": state}

        out[g] = reset
    if spec.cameras:
        out[CAMERAS] = blank_cameras
    return out


def dims_of(spec: Any) -> dict[str, list[str]]:
    """``{change: the state dims it resets}`` (none for the cameras)."""
    groups = {g: [spec.state[i].name for i in idx] for g, idx in state_groups(spec).items()}
    return {**groups, **({CAMERAS: []} if spec.cameras else {})}


def gripper_dims(spec: Any, robot: str) -> tuple[int, int]:
    """(state index, action index) of ``robot``'s first gripper dim."""
    s = state_groups(spec).get("gripper", [])
    a = np.flatnonzero(spec.gripper_action_mask)
    if not s or not len(a):
        raise ChorusError(f"robot '{robot}' has no gripper in its {'state' if not s else 'actions'}")
    return s[0], int(a[0])


def gripper_reading(obs: Mapping[str, Any], spec: Any, grip: int) -> float:
    """The gripper reading of a query's newest state (a query may stack a history on a leading axis)."""
    return float(np.asarray(obs["state"], np.float32).reshape(-1, spec.state_dim)[-1, grip])


def flips(chunk: np.ndarray, closed: bool, grip: int, window: int, open_below: float) -> bool:
    """Whether ``chunk`` ((H, D)) moves the gripper to the other side of ``open_below`` in its first
    ``window`` actions."""
    cmd = np.asarray(chunk)[:window, grip]
    return bool((cmd < open_below).any() if closed else (cmd >= open_below).any())


def attribute(
    infer: Callable[[str, dict], np.ndarray],
    robot: str,
    spec: Any,
    state_mean: np.ndarray,
    recorded: Sequence[tuple[dict, np.ndarray]],
    *,
    window: int,
    closed_above: float,
    open_below: float,
    progress: Callable[[int], None] | None = None,
) -> list[Side]:
    """Ask every recorded ``(obs, served chunk)`` again, as sent and under each change (torch seeded by the
    query's index, the same for every change), and count per side. See the module's docstring."""
    s_grip, a_grip = gripper_dims(spec, robot)
    changes = changes_of(spec, np.asarray(state_mean, np.float32))
    sides = {name: Side(name, stops=dict.fromkeys(changes, 0), starts=dict.fromkeys(changes, 0)) for name in SIDES}

    def ask(obs: dict, k: int) -> np.ndarray:
        torch.manual_seed(k)
        return np.asarray(infer(robot, obs))

    for k, (obs, served) in enumerate(recorded):
        closed = gripper_reading(obs, spec, s_grip) >= closed_above
        side = sides["closed" if closed else "open"]
        side.queries += 1
        base = flips(ask(obs, k), closed, a_grip, window, open_below)
        side.flips += base
        side.agree += base == flips(served, closed, a_grip, window, open_below)
        for name, change in changes.items():
            now = flips(ask(change(obs), k), closed, a_grip, window, open_below)
            side.stops[name] += base and not now
            side.starts[name] += now and not base
        if progress is not None:
            progress(k + 1)
    return [sides[n] for n in SIDES]


class Recording:
    """A served policy that keeps a copy of every query ``robot`` makes and of its answer."""

    def __init__(self, policy: Any, robot: str) -> None:
        if robot not in policy.robots:
            raise ChorusError(f"the policy knows no robot '{robot}' (robots: {sorted(policy.robots)})")
        self.policy, self.robot = policy, robot
        self.robots = policy.robots
        self.recorded: list[tuple[dict, np.ndarray]] = []

    def metadata(self) -> dict[str, Any]:
        return self.policy.metadata()

    def check(self, robot: str, obs: Mapping[str, Any]) -> None:
        self.policy.check(robot, obs)

    def infer_batch(self, queries: Sequence[Query], **kw: Any) -> list[np.ndarray]:
        out = self.policy.infer_batch(queries, **kw)
        for q, chunk in zip(queries, out, strict=True):
            if q.robot == self.robot:
                self.recorded.append((copy.deepcopy(dict(q.obs)), np.array(chunk, copy=True)))
        return out


def gripper_probe(
    checkpoint: str | Path,
    task_name: str,
    robot: str,
    settings: EvalSettings,
    *,
    closed_above: float = 0.5,
    progress: Callable[[str, int, int], None] | None = None,
) -> GripperReport:
    """Roll ``checkpoint`` out on ``settings``' scenes, record ``robot``'s queries, and ask them again (see
    the module's docstring). ``progress(stage, done, total)``: after each episode ("rollouts") and each
    query asked again ("queries")."""
    from chorus_client import execution_chunk

    from chorus import compute
    from chorus.eval.methods import method_of_checkpoint
    from chorus.eval.probes import checkpoints_of
    from chorus.runtime.evaluate import serve_checkpoints
    from chorus.runtime.rollout import run_rollout
    from chorus.sim.tasks import get_task

    tell = progress or (lambda *_: None)
    task = get_task(task_name)
    names = [p.name for p in task.robots()]
    if robot not in names:
        raise ChorusError(f"task '{task_name}' has no robot '{robot}' (robots: {names})")
    if robot in settings.scripted:
        raise ChorusError(f"'{robot}' is scripted in these settings, so no policy is asked: drop it from --scripted")
    if not 0.0 < closed_above <= 1.0:
        raise ChorusError(f"--closed-above is a gripper reading in (0, 1], got {closed_above}")
    ckpts = checkpoints_of(checkpoint, [robot])
    path = ckpts.get(robot, ckpts.get("team")) if isinstance(ckpts, dict) else ckpts
    method = method_of_checkpoint(path)
    if method.deployment.name != DECENTRALIZED.name:
        raise ChorusError(
            f"{path} is a centralized policy: its queries carry the whole team, not one robot's own view; "
            "probe a decentralized one (CHORUS, w/o WS, diffusion)"
        )
    recording: list[Recording] = []  # the one of the checkpoint that serves the robot

    def load(p: str) -> Any:
        policy = method.load(p, noise_scale=settings.noise_scale)
        if str(p) != str(path):
            return policy
        if robot in policy.robots and robot not in getattr(policy, "stats", {}):
            raise ChorusError(f"{path} keeps no training statistics for '{robot}' to reset its state to")
        recording.append(Recording(policy, robot))
        return recording[0]

    scores, requests = [], 0
    with serve_checkpoints(ckpts, load) as connect:
        for i, (seed, distractors) in enumerate(settings.scenes()):
            torch.manual_seed(seed)
            rep = run_rollout(task_name, connect, settings, seed=seed, distractors=distractors,
                              deployment=method.deployment)  # fmt: skip
            scores.append(rep.score)
            requests += int(rep.robots[robot]["requests"])
            tell("rollouts", i + 1, settings.episodes)
        rec = recording[0]
        spec = rec.policy.robots[robot].spec
        stats = rec.policy.stats[robot]
        window_s = settings.execution_s or task.execution_s
        window = execution_chunk(spec.control_hz, window_s)
        open_below = settings.gripper_open_below or 0.5
        sides = compute.run(
            lambda: attribute(
                lambda r, obs: rec.policy.infer_batch([Query(r, obs)])[0], robot, spec, stats.state.mean,
                rec.recorded, window=window, closed_above=closed_above, open_below=open_below,
                progress=lambda k: tell("queries", k, len(rec.recorded)),
            )
        )  # fmt: skip
    s_grip, _ = gripper_dims(spec, robot)
    last = [gripper_reading(o, spec, s_grip) for o, _ in rec.recorded]
    readings = np.histogram(np.clip(last, 0.0, 1.0), bins=10, range=(0.0, 1.0))[0].tolist()
    return GripperReport(robot, settings.episodes, window / spec.control_hz, closed_above, open_below, dims_of(spec),
                         sides, scores, requests, readings)  # fmt: skip


def write_json(report: GripperReport, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report.to_json(), indent=1) + "\n")
