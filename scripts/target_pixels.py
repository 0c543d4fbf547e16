"""How many pixels of a robot's grasp target, and of the object it belongs to, its own cameras show at the
policy's resolution, at two moments of scripted episodes: when the robot's cue fires and when its scripted
gripper first closes. A policy that reads 16 px patches cannot aim at a part that covers a pixel or two.

    python scripts/target_pixels.py tape_measure kinova case_held_up tape_tab tape_case

prints, per episode and camera, the target's and the object's pixels (of 64 x 64) and the patches they touch,
and the scripted episode's score (``--tab-half``: the same with a tape tab of other half sizes).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen, before MuJoCo is first imported

import mujoco
import numpy as np

from chorus.errors import ChorusError
from chorus.sim.cue import CueWatch
from chorus.sim.cues import changed_patches
from chorus.sim.tasks import TaskConfig, get_task, tape_measure
from chorus.sim.team import SimTeam, run_episode, scripted_controllers

CLOSED = 0.75  # the commanded gripper (0 open .. 1 closed) above this counts as closing, as in chorus.eval.probes


def count(seg: np.ndarray, geom: int, patch: int) -> tuple[int, int]:
    """(pixels showing ``geom``, patches with any of them) of one (H, W, 2) segmentation render."""
    mask = (seg[..., 0] == geom) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    return int(mask.sum()), int(changed_patches(mask, patch, 0.0).sum())  # a patch with any of its pixels


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("task")
    p.add_argument("robot")
    p.add_argument("cue", help="one of the robot's cues (chorus sim cues)")
    p.add_argument("target", help="the geom it should grasp")
    p.add_argument("object", help="the geom the target belongs to")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--patch", type=int, default=16)
    p.add_argument(
        "--tab-half", type=float, nargs=3, metavar=("X", "Y", "Z"),
        help="tape_measure only, a design study: the tab's half sizes (m) instead of the task's TAB_HALF",
    )  # fmt: skip
    a = p.parse_args()
    if a.size <= 0 or a.patch <= 0 or a.size % a.patch:
        p.error(f"--size {a.size} must be a positive whole number of --patch {a.patch} px patches")
    try:
        task = get_task(a.task)
    except ChorusError as e:
        p.error(str(e))
    cue = next((c for c in task.cues if c.robot == a.robot and c.event == a.cue), None)
    if cue is None:
        p.error(f"{a.task} has no cue {a.cue!r} for {a.robot!r}: {[(c.robot, c.event) for c in task.cues]}")
    if a.tab_half is not None:
        if a.task != "tape_measure" or min(a.tab_half) <= 0:
            p.error("--tab-half takes three positive half sizes, for tape_measure")
        tape_measure.TAB_HALF = tuple(a.tab_half)
    print(f"{'episode':>7} {'moment':>9} {'camera':>8} {a.target + ' px':>12} {'patches':>7} {a.object + ' px':>14}")
    for s in range(a.seed, a.seed + a.episodes):
        team = SimTeam(get_task(a.task, TaskConfig((a.size, a.size))), seed=s)
        try:
            w = team.world
            ids = w.geom_id(a.target), w.geom_id(a.object)
            missing = [g for g, i in zip((a.target, a.object), ids, strict=True) if i < 0]
            if missing:
                p.error(f"{a.task} has no geom named {', '.join(missing)}")
            cams = [k.name for k in team.handles[a.robot].spec.cameras]
            watch, seen = CueWatch([cue]), {}

            def on_tick(t: float, tm, s=s, w=w, watch=watch, seen=seen, cams=cams, ids=ids) -> None:
                moments = ["cue"] if watch.update(tm.task, w, t) else []
                if "close" not in seen and float(w.targets[a.robot][3]) > CLOSED:
                    moments.append("close")
                for m in moments:
                    seen[m] = t
                    for c in cams:
                        seg = w.render(f"{a.robot}/{c}", a.size, a.size, segmentation=True)
                        (tp, tpatch), (op, _) = count(seg, ids[0], a.patch), count(seg, ids[1], a.patch)
                        print(f"{s:>7} {m:>5} {t:4.1f} {c:>8} {tp:>12} {tpatch:>7} {op:>14}")

            run_episode(team, scripted_controllers(team), on_tick=on_tick)
            print(f"{s:>7} scripted score {team.task.score():.1f}")
        finally:
            team.close()


if __name__ == "__main__":
    main()
