"""Teacher-forced plans, behind `chorus eval teacher`: on its demonstrations' own observations, does a
policy plan its hand to where each demonstration went?

For every episode of one robot in a team dataset, the first tick its demonstrated gripper command closes
(at or above ``closed_above``) is the demonstrated grasp; for each ``before`` (ticks ahead of it) the
policy is given that episode's observation ``before`` ticks earlier, exactly as training cut it, and its
chunk's hand position ``before`` actions on is compared with the demonstrated one at the close, across
episodes, per axis: the gain (slope of planned on demonstrated), the correlation, the demonstrations'
spread and the mean error. The same with every camera blanked says what of it the cameras carry.

A policy that follows the demonstrations here (gain near 1, small error) but misses in closed loop
fails on the states its own loop reaches, not on reading its cameras; one that does not follow them
here underfits them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chorus.errors import ChorusError

ITEM_KEYS = ("prompt", "state", "state_dim_mask", "images", "image_masks")


@dataclass
class AxisFit:
    gain: float  # slope of the planned on the demonstrated position across episodes (nan: no spread)
    corr: float
    spread: float  # the demonstrated positions' std across episodes, m
    error: float  # mean |planned - demonstrated|, m


@dataclass
class OffsetRow:
    before: int  # ticks ahead of the demonstrated close the observation is taken
    seconds: float
    episodes: int
    sees: list[AxisFit]  # per hand axis
    blind: list[AxisFit]  # ... with every camera blanked
    plan_closes: float | None  # median tick of the plan's own close (cameras on); None: no plan closes
    no_close: int  # plans (cameras on) that never close within the chunk


@dataclass
class TeacherReport:
    robot: str
    data: str
    axes: list[str]
    episodes: int  # the robot's episodes in the dataset
    without_close: int  # of those, episodes whose demonstration never closes the gripper
    rows: list[OffsetRow]

    def lines(self) -> list[str]:
        out = [
            f"{self.robot}: {self.episodes - self.without_close} of {self.episodes} demonstrations close the gripper "
            f"({self.data}); the plan's hand position at the demonstrated close against the demonstrated one, "
            "across episodes (gain, correlation, error; spread: the demonstrations')",
            f"{'before':>8} {'axis':>6} {'spread':>8} | {'gain':>6} {'r':>5} {'error':>8} | "
            f"{'blanked: gain':>13} {'r':>5} {'error':>8} | plan closes at (cameras on)",
        ]
        for row in self.rows:
            closes = "never" if row.plan_closes is None else f"tick {row.plan_closes:.0f} (true {row.before})"
            for i, (axis, a, b) in enumerate(zip(self.axes, row.sees, row.blind, strict=True)):
                when = f"{row.seconds:.1f} s" if i == 0 else ""
                tail = f"{closes}, {row.no_close} of {row.episodes} never" if i == 0 else ""
                out.append(
                    f"{when:>8} {axis:>6} {a.spread * 100:6.1f}cm | {_num(a.gain):>6} {_num(a.corr):>5} "
                    f"{a.error * 100:6.1f}cm | {_num(b.gain):>13} {_num(b.corr):>5} {b.error * 100:6.1f}cm | {tail}"
                )
        return out

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _num(x: float) -> str:
    return "–" if not np.isfinite(x) else f"{x:.2f}"


def fit(planned: np.ndarray, shown: np.ndarray) -> list[AxisFit]:
    """(N, k) planned and demonstrated positions -> per axis how the plan follows the demonstrations."""
    out = []
    for p, d in zip(planned.T, shown.T, strict=True):
        dc, pc = d - d.mean(), p - p.mean()
        var = float((dc * dc).sum())
        spread_p = float((pc * pc).sum())
        gain = float((dc * pc).sum() / var) if var > 1e-12 else float("nan")
        corr = float((dc * pc).sum() / np.sqrt(var * spread_p)) if var > 1e-12 and spread_p > 1e-12 else float("nan")
        out.append(AxisFit(gain, corr, float(d.std()), float(np.abs(p - d).mean())))
    return out


def first_close(gripper: np.ndarray, closed_above: float) -> int | None:
    """The first tick a gripper command is at or above ``closed_above``, after an open one."""
    shut = gripper >= closed_above
    opened = np.flatnonzero(~shut)
    if not len(opened):
        return None
    after = np.flatnonzero(shut[opened[0] :])
    return int(opened[0] + after[0]) if len(after) else None


def teacher_probe(
    policy: Any,
    data: str | Path,
    robot: str,
    *,
    before: Sequence[int] = (6, 18, 30, 45),
    closed_above: float = 0.5,
    progress: Callable[[int, int], None] | None = None,
) -> TeacherReport:
    """``policy``: a :class:`chorus.policy.Policy` serving ``robot``; ``data``: a team dataset with that
    robot's demonstrations (its training data, or new ones). ``progress(done, total)`` after each episode."""
    from chorus.data.team import TeamDataset
    from chorus.data.tuples import TeamTupleDataset, TupleConfig

    if robot not in policy.robots:
        raise ChorusError(
            f"this policy serves {sorted(policy.robots)}, not '{robot}': name one of those, or give the checkpoint "
            f"that serves '{robot}'"
        )
    if not 0.0 < closed_above <= 1.0:
        raise ChorusError(f"--closed-above is a gripper command in (0, 1], got {closed_above}")
    horizon = policy.horizon
    bad = [b for b in before if not 0 < b < horizon]
    if not before or bad:
        raise ChorusError(f"--before takes ticks in 1..{horizon - 1} (the plan's horizon), got {list(before)}")
    team = TeamDataset(data)
    if robot not in team.robot_names:
        raise ChorusError(f"{data} has no robot '{robot}' (robots: {team.robot_names})")
    spec = policy.robots[robot].spec
    groups = [d.group for d in spec.action]
    hand = [i for i, g in enumerate(groups) if g == "ee_pos"]
    grip = [i for i, g in enumerate(groups) if g == "gripper"]
    if not hand or not grip:
        raise ChorusError(f"'{spec.key}' has no end-effector position or no gripper among its actions to compare")
    meta = policy.meta
    config = TupleConfig(
        horizon=horizon,
        image_hw=meta.image_hw,
        norm_mode=meta.norm_mode,
        min_spread=meta.min_spread,
        delta_groups=meta.delta_groups,
        blind=meta.blind,
    )  # the tuples as the policy's training cut them
    tuples = TeamTupleDataset(team, policy.stats, config)
    source = team.robot(robot)
    pipe = policy.pipelines[robot]
    episodes = team.episodes_of(robot)
    planned: dict[int, dict[str, list[np.ndarray]]] = {b: {"sees": [], "blind": [], "shown": []} for b in before}
    plan_close: dict[int, list[int | None]] = {b: [] for b in before}
    without = 0
    for n, e in enumerate(episodes):
        ep = source.dataset.episode(e)
        close = first_close(ep.action[:, grip[0]], closed_above)
        offsets = [] if close is None else [b for b in before if close - b >= 0]
        without += close is None
        items = []
        for b in offsets:
            it = tuples[tuples.tuple_index(robot, e, close - b)]
            item = {k: it[k] for k in ITEM_KEYS}
            dark = {**item, "images": {s: torch.zeros_like(v) for s, v in item["images"].items()}}
            items += [item, dark]
        if items:
            torch.manual_seed(0)
            chunks = policy.sample(items)  # (2 * len(offsets), H, 32): each offset as seen, then blanked
            for j, b in enumerate(offsets):
                state = ep.state[close - b].astype(np.float64)
                sees, blind = (pipe.outputs(chunks[2 * j + v], state) for v in (0, 1))  # (H, action_dim) each
                planned[b]["sees"].append(sees[b, hand])
                planned[b]["blind"].append(blind[b, hand])
                planned[b]["shown"].append(ep.action[close, hand])
                shut = np.flatnonzero(sees[:, grip[0]] >= closed_above)
                plan_close[b].append(int(shut[0]) if len(shut) else None)
        if progress is not None:
            progress(n + 1, len(episodes))
    rows = []
    for b in before:
        got = planned[b]
        if len(got["shown"]) < 2:
            continue
        shown = np.array(got["shown"])
        closes = [c for c in plan_close[b] if c is not None]
        rows.append(
            OffsetRow(
                before=b,
                seconds=b / spec.control_hz,
                episodes=len(shown),
                sees=fit(np.array(got["sees"]), shown),
                blind=fit(np.array(got["blind"]), shown),
                plan_closes=float(np.median(closes)) if closes else None,
                no_close=len(plan_close[b]) - len(closes),
            )
        )
    if not rows:
        raise ChorusError(f"fewer than 2 of '{robot}''s demonstrations in {data} close the gripper that far ahead")
    axes = [spec.action[i].name for i in hand]
    return TeacherReport(robot, str(data), axes, len(episodes), without, rows)


def write_json(report: TeacherReport, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report.to_json(), indent=1) + "\n")
