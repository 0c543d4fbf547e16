"""Where a policy's grasps go wrong: decentralized rollouts logged per control tick.

Serves a checkpoint on localhost, runs ``--episodes`` scenes from ``--seed`` (torch's generator seeded with
the scene seed before each, so two checkpoints meet the same policy noise), and records every tick's
hand and grasp-target positions (basket_lift: each arm's handle; tape_measure: the YAM's grasp on the case,
the Kinova's on the blade's tab; handover: each robot's grasp point on the book) and gripper commands.
Prints, per robot, how often it grasped and where its hand was (relative to its target, mm) on the tick it
first closed; then the score and full successes (basket_lift also: in how many episodes the basket once
rested on the mat with both hands off it after both had held it, and in how many a hand took hold again
after that) — the numbers in docs/demo.md's last section and
docs/experiments.md's YAM section. ``--trace`` also prints the first episode every 0.5 s:

    python scripts/diagnose_grasps.py CHECKPOINT [--task basket_lift] [--episodes 30] [--seed 3000]
        [--execution-s 3] [--trace] [--scripted yam] [--perturb left] [--gripper-open-below 0.5]
        [--noise-scale 0]

three_robot_transport's targets are the YAMs' basket handles and the Kinova's door handle (its "grasped" is
the door opened).

CHECKPOINT is one checkpoint for the whole team, or a harness ``models.json`` (its ``robots`` map names a
checkpoint per robot: the per-robot policies of CHORUS w/o WS and the diffusion baseline).

``--scripted ROBOT`` drives that robot with the task's scripted operator (Q2's protocol: only the other
robot's policy is under test); ``--perturb`` is the handover's teammate perturbation.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from chorus.errors import ChorusError
from chorus.policy import check_noise_scale
from chorus.runtime.evaluate import serve_checkpoints
from chorus.runtime.rollout import mean_ci, run_rollout

CLOSED = 0.75  # a gripper command above this counts as "closing"


#: task -> ({robot: the outcome event that says it got hold of its object}, where each robot's grasp should be)
TASKS = {
    "basket_lift": ({"arx": "arx_grasped", "kinova": "kinova_grasped"}, lambda task, w, r: task.handle_pos(w, r)),
    "tape_measure": ({"yam": "yam_grasped", "kinova": "pulled"}, lambda task, w, r: task.grasp_point(w, r)),
    "handover": ({"yam": "yam_held", "kinova": "kinova_holds"}, lambda task, w, r: task.grasp_point(w, r)),
    "three_robot_transport": (
        {"kinova": "door_opened", "yam1": "yam1_grasped", "yam2": "yam2_grasped"},
        lambda task, w, r: task.door_handle_pos(w) if r == "kinova" else task.handle_pos(w, r),
    ),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--task", default="basket_lift", choices=sorted(TASKS))
    ap.add_argument("--execution-s", type=float, default=None, help="default: the task's")
    ap.add_argument("--trace", action="store_true", help="print the first episode's hands every 0.5 s")
    ap.add_argument("--scripted", nargs="*", default=[], help="robots driven by the task's scripted operator")
    ap.add_argument("--perturb", default=None, help="the task's teammate perturbation (handover: left | right)")
    ap.add_argument("--gripper-open-below", type=float, default=0.0, help="the executors' gripper dead band (0 = off)")
    ap.add_argument("--noise-scale", type=float, default=1.0, help="sampling noise scale (0: deterministic)")
    a = ap.parse_args()
    try:
        check_noise_scale(a.noise_scale)  # before anything is served
    except ChorusError as e:
        ap.error(str(e))
    if not 0.0 <= a.gripper_open_below < 1.0:
        ap.error(f"--gripper-open-below is a fraction in [0, 1), got {a.gripper_open_below}")
    held, target = TASKS[a.task]
    robots = tuple(held)
    scores, rows = [], {r: [] for r in robots}
    placements: list[dict[str, bool]] = []
    try:
        with serve_checkpoints(_checkpoints(a.checkpoint, robots), noise_scale=a.noise_scale) as connect:
            for seed in range(a.seed, a.seed + a.episodes):
                log: dict[str, list] = {r: [] for r in robots}
                after: dict[str, bool] = {"placed": False, "regrasped": False}

                def sink(team, _views, t, log=log, after=after) -> None:
                    w, task = team.world, team.task
                    for r in robots:
                        ee, _ = w.controllers[r].ee_world(w.data)
                        log[r].append((t, ee - target(task, w, r), float(w.targets[r][3]), _base_xy(w, r)))
                    if a.task == "basket_lift":
                        _track_placement(task, w, robots, after)

                torch.manual_seed(seed)
                rep = run_rollout(
                    a.task,
                    connect,
                    seed=seed,
                    execution_s=a.execution_s,
                    frame_sink=sink,
                    scripted=tuple(a.scripted),
                    perturb=a.perturb,
                    gripper_open_below=a.gripper_open_below,
                )
                scores.append(rep.score)
                placements.append(after)
                if a.trace and seed == a.seed:
                    _print_trace(log)
                for r in robots:
                    close = next(((t, off) for t, off, grip, _ in log[r] if grip > CLOSED), None)
                    rows[r].append((bool(rep.outcome.get(held[r])), close))
    except ChorusError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in robots:
        closes = [c for _, c in rows[r] if c is not None]
        offs = np.array([off for _, off in closes]) * 1000 if closes else np.zeros((0, 3))
        print(
            f"{r}: {held[r]} {sum(g for g, _ in rows[r])}/{a.episodes}; first close at "
            f"{np.median([t for t, _ in closes]) if closes else float('nan'):.1f} s (median), hand - target "
            f"|x| {np.median(np.abs(offs[:, 0])):.0f}, |y| {np.median(np.abs(offs[:, 1])):.0f}, "
            f"z {np.median(offs[:, 2]):+.0f} mm (median over {len(closes)} closes)"
        )
    both = sum(all(rows[r][i][0] for r in robots) for i in range(a.episodes))
    m, ci = mean_ci(scores)
    print(f"score {m:.2f} ± {ci:.2f} (95%) over {a.episodes}; both grasped {both}; full {scores.count(1.0)}")
    if a.task == "basket_lift":
        placed = [p for p in placements if p["placed"]]
        print(
            f"placed on the mat and let go {len(placed)}/{a.episodes}; a hand took hold again after that in "
            f"{sum(p['regrasped'] for p in placed)}; of those placed, off the mat or tilted at the end "
            f"{sum(not p['on_mat_at_end'] for p in placed)}"
        )
    return 0


def _checkpoints(arg: str, robots: tuple[str, ...]) -> str | dict[str, str]:
    """A checkpoint directory as it is, or a harness models.json's {robot: checkpoint} for ``robots``."""
    path = Path(arg)
    if path.suffix != ".json":
        return arg
    try:
        named = json.loads(path.read_text())["robots"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ChorusError(f"{arg} is not a harness models.json with a 'robots' map ({e})") from None
    missing = [r for r in robots if r not in named]
    if missing:
        raise ChorusError(f"{arg} names no checkpoint for {', '.join(missing)} (it has {', '.join(named)})")
    return {r: str(named[r]) for r in robots}


def _track_placement(task, world, robots: tuple[str, ...], after: dict[str, bool]) -> None:
    """basket_lift after the task is done: was the basket set down on the mat (both had held it, neither
    holds it now), and did a hand take hold of it again later (a policy that does not stop)?"""
    held = [world.grasping(r, {task.handle_geom(world, r)}) for r in robots]
    both_held = all(task.outcome.get(f"{r}_grasped", False) for r in robots)
    on_mat = task.on_mat(world)
    if not after["placed"] and both_held and on_mat and not any(held):
        after["placed"] = True
    elif after["placed"] and any(held):
        after["regrasped"] = True
    after["on_mat_at_end"] = on_mat


def _base_xy(world, robot: str) -> np.ndarray:
    """A robot's base position in the world (m)."""
    return world.data.xpos[world.controllers[robot].base_body][:2].copy()


def _print_trace(log: dict[str, list]) -> None:
    """Every 0.5 s of the episode: each robot's hand - target (mm), gripper command and how far its base
    has moved from its start (mm, world x y)."""
    print("t (s)  " + "  ".join(f"{r}: dx dy dz (mm) grip [base dx dy]" for r in log))
    marks = np.arange(0.0, max(row[0] for row in next(iter(log.values()))) + 1e-9, 0.5)
    for m in marks:
        cols = []
        for rows in log.values():
            _, off, grip, base = min(rows, key=lambda row: abs(row[0] - m))
            moved = (base - rows[0][3]) * 1000
            hand = " ".join(f"{v:+5.0f}" for v in off * 1000)
            cols.append(f"{hand} {grip:4.2f} [{moved[0]:+4.0f} {moved[1]:+4.0f}]")
        print(f"{m:5.1f}  " + "   ".join(cols))


if __name__ == "__main__":
    raise SystemExit(main())
