"""Simulator speed: control steps per second with and without cameras, and collection throughput.

    python benchmarks/sim.py [--ticks 200] [--episodes 4] [--out benchmarks/results/sim.json]

A control step is one tick of the team's fastest robot (basket_lift: both robots at 10 Hz, 0.1 s of
physics per step; handover: YAM 30 Hz + Kinova 15 Hz, 1/30 s per step), with the scripted operators
commanding every robot on its own ticks. "cameras" renders each acting robot's two views (four views
per step when both act). The steps/s part runs pinned to one CPU core. Then `collect` with 1 and 2
worker processes gives episodes per minute (64 px cameras, rendering and video encoding included).
Prints a table and writes JSON.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro
from rich.console import Console

from chorus.sim.collect import collect
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.team import SimTeam, run_episode, scripted_controllers
from common import args_dict, machine, save, table


@dataclass(frozen=True)
class Args:
    ticks: int = 200  # control steps timed per configuration
    episodes: int = 4  # episodes per collect run
    out: Path = Path("benchmarks/results/sim.json")


def steps_per_second(task_name: str, image: int | None, ticks: int) -> float:
    task = get_task(task_name, TaskConfig((image or 64, image or 64)))
    team = SimTeam(task, seed=0)
    ctl = scripted_controllers(team)
    if image is not None:  # observe through the robots' own cameras, as a policy would
        for c in ctl.values():
            c.privileged = False  # type: ignore[attr-defined]
    hz = max(h.control_hz for h in team.handles.values())
    try:
        for h in team.handles.values():  # warm-up: renderer contexts
            h.observe()
        t = time.perf_counter()
        run_episode(team, ctl, horizon_s=ticks / hz)
        return ticks / (time.perf_counter() - t)
    finally:
        team.close()


def main(args: Args) -> dict:
    console = Console()
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if affinity:
        os.sched_setaffinity(0, {min(affinity)})
    rows = []
    for task in ("basket_lift", "handover"):
        for image in (None, 64, 96):
            rate = steps_per_second(task, image, args.ticks)
            cams = "none" if image is None else f"2 per robot, {image} px"
            rows.append({"task": task, "cameras": cams, "steps_per_s": rate})
    if affinity:
        os.sched_setaffinity(0, affinity)
    collect_rows = []
    for task in ("basket_lift", "handover"):
        for workers in (1, 2):
            with tempfile.TemporaryDirectory() as tmp:
                t = time.perf_counter()
                rep = collect(task, args.episodes, Path(tmp) / "team", workers=workers, seed=100)
                wall = time.perf_counter() - t
            collect_rows.append(
                {
                    "task": task,
                    "workers": workers,
                    "episodes": rep.kept,
                    "attempts": rep.attempts,
                    "episodes_per_min": 60 * rep.attempts / wall,
                    "realtime_factor": rep.sim_seconds / wall,
                }
            )
    result = {
        "benchmark": "sim",
        "args": args_dict(args),
        "machine": machine(),
        "steps": rows,
        "collect": collect_rows,
    }
    t1 = table("control steps per second (one core)", "task", "cameras", "steps/s", "vs no cameras")
    for r in rows:
        base = next(x["steps_per_s"] for x in rows if x["task"] == r["task"] and x["cameras"] == "none")
        t1.add_row(r["task"], r["cameras"], f"{r['steps_per_s']:.0f}", f"{r['steps_per_s'] / base:.2f}x")
    console.print(t1)
    t2 = table("sim collect (64 px, rendering + video encoding)", "task", "workers", "episodes/min", "x real time")
    for r in collect_rows:
        t2.add_row(r["task"], str(r["workers"]), f"{r['episodes_per_min']:.1f}", f"{r['realtime_factor']:.1f}")
    console.print(t2)
    return save(result, args.out, console)


if __name__ == "__main__":
    main(tyro.cli(Args))
