"""A teammate held back: does a robot's first close move with the cue it waits for, or keep its own time?

The same scenes are rolled out once per delay of the teammate's start (``EvalSettings.start_delay_s``,
which holds a scripted operator as it holds a policy's controller). Holding the teammate back moves its
cue (handover: the book presented) later in every scene; a robot whose cameras time its close moves its
close with it, one that times itself from its own state (or its own drift in closed loop) does not. The
measure is the scene-paired slope of the first close's time on the cue's time: per scene, both times are
taken relative to their mean over the runs where the scene had both, and the slope is fitted through
all scenes at once (1: it waits for what it sees; 0: it keeps its own time). Its interval resamples scenes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from chorus.errors import ChorusError
from chorus.eval.probes import GraspReport, grasps
from chorus.runtime.settings import EvalSettings

#: (cue time, first close time) of one scene over the runs where it had both, s
Scene = list[tuple[float, float]]


def paired_slope(scenes: Sequence[Scene]) -> float:
    """Slope of close on cue within scenes (scenes with fewer than two runs carry no information); NaN
    when the cue never moved."""
    num = den = 0.0
    for pairs in scenes:
        if len(pairs) < 2:
            continue
        a = np.asarray(pairs, np.float64)  # (runs, 2)
        q, c = a[:, 0] - a[:, 0].mean(), a[:, 1] - a[:, 1].mean()
        num += float(q @ c)
        den += float(q @ q)
    return num / den if den > 0 else float("nan")


def slope_interval(scenes: Sequence[Scene], *, draws: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap interval of :func:`paired_slope`, resampling scenes."""
    rng = np.random.default_rng(seed)
    n = len(scenes)
    boot = [paired_slope([scenes[i] for i in rng.integers(0, n, n)]) for _ in range(draws)]
    boot = [b for b in boot if np.isfinite(b)]
    if not boot:
        return float("nan"), float("nan")
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(lo), float(hi)


@dataclass
class HoldBackReport:
    robot: str  # whose first close is timed
    cue: str
    teammate: str  # who was held back
    delays: list[float]
    runs: list[GraspReport]  # one per delay, the same scenes

    def scenes(self) -> list[Scene]:
        by: dict[tuple[int, bool], Scene] = {}  # a clean scene and a cluttered one may share a seed
        for run in self.runs:
            for row in run.robots[self.robot].rows:
                if row["cue_s"] is not None and row["first_close_s"] is not None:
                    by.setdefault((row["scene"], row["distractors"]), []).append((row["cue_s"], row["first_close_s"]))
        return list(by.values())

    @cached_property
    def fit(self) -> tuple[float, float, float, int]:
        """(slope, interval low, high, scenes used): the bootstrap once for the lines and the JSON."""
        scenes = self.scenes()
        return (paired_slope(scenes), *slope_interval(scenes), sum(len(s) >= 2 for s in scenes))

    def lines(self) -> list[str]:
        out = []
        for d, run in zip(self.delays, self.runs, strict=True):
            g = run.robots[self.robot]
            full = sum(1 for s in run.scores if s >= 1.0)
            out.append(f"{self.teammate} held back {d:g} s: {g.event} {g.grasped}/{run.episodes}, success "
                       f"{full}/{run.episodes}; {g.cue_line(self.robot)}")  # fmt: skip
        slope, lo, hi, used = self.fit
        out.append(
            f"{self.robot}: its first close moves with {self.cue} by {slope:+.2f} s a second [{lo:+.2f}, {hi:+.2f}] "
            f"(scene-paired slope over {used} scenes with a close and the cue in two or more runs, 95 % "
            "bootstrap over scenes; 1: it waits for what it sees, 0: it keeps its own time)"
        )
        return out

    def to_json(self) -> dict[str, Any]:
        slope, lo, hi, _ = self.fit
        return {
            "robot": self.robot,
            "cue": self.cue,
            "teammate": self.teammate,
            "delays_s": self.delays,
            "slope": slope,
            "interval": [lo, hi],
            "runs": [r.to_json() for r in self.runs],
        }


def check_hold_back(task_name: str, teammate: str, delays: Sequence[float], close_cue: tuple[str, str] | None) -> None:
    from chorus.sim.tasks import get_task

    names = [p.name for p in get_task(task_name).robots()]
    if close_cue is None:
        raise ChorusError("--hold-back needs --close-cue ROBOT EVENT: the cue whose timing it moves")
    if teammate not in names:
        raise ChorusError(f"--hold-back: '{teammate}' is not a robot of task '{task_name}' ({', '.join(names)})")
    if teammate == close_cue[0]:
        raise ChorusError(f"--hold-back holds a teammate back: {teammate} is the robot whose close is timed")
    if len(set(delays)) < 2 or any(not (np.isfinite(d) and d >= 0) for d in delays):
        raise ChorusError(f"--hold-back-s needs two or more different delays, finite seconds >= 0 (got {list(delays)})")


def hold_back(
    checkpoint: str | Path,
    task_name: str,
    settings: EvalSettings,
    close_cue: tuple[str, str] | None,
    teammate: str,
    delays: Sequence[float],
) -> HoldBackReport:
    """Roll the same scenes out with ``teammate`` held back by each of ``delays`` (s, on top of any start
    delay ``settings`` give it) and time ``close_cue``'s robot's first close against the cue."""
    check_hold_back(task_name, teammate, delays, close_cue)
    assert close_cue is not None  # checked above
    runs = []
    for d in delays:
        start = dict(settings.start_delay_s)
        start[teammate] = start.get(teammate, 0.0) + float(d)
        held = dataclasses.replace(settings, start_delay_s=start)
        runs.append(grasps(checkpoint, task_name, held, close_cue=close_cue))
    return HoldBackReport(close_cue[0], close_cue[1], teammate, [float(d) for d in delays], runs)
