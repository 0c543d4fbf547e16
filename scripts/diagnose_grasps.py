"""Where a basket_lift policy's grasps go wrong: decentralized rollouts logged per control tick.

Serves a checkpoint on localhost, runs ``--episodes`` scenes from ``--seed`` (torch's generator seeded with
the scene seed before each, so two checkpoints meet the same policy noise), and records every tick's
hand and handle positions and gripper commands. Prints, per robot, how often it grasped and where its
hand was (relative to the handle, mm) on the tick it first closed; then the score, both robots' grasps
and full successes — the numbers in docs/demo.md's last section:

    python scripts/diagnose_grasps.py CHECKPOINT [--episodes 30] [--seed 3000] [--execution-s 3]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from chorus.errors import ChorusError
from chorus.runtime.evaluate import serve_checkpoints
from chorus.runtime.rollout import mean_ci, run_rollout

ROBOTS = ("arx", "kinova")
CLOSED = 0.75  # a gripper command above this counts as "closing"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--execution-s", type=float, default=None, help="default: the task's (5 s)")
    a = ap.parse_args()
    scores, rows = [], {r: [] for r in ROBOTS}
    try:
        with serve_checkpoints(a.checkpoint) as connect:
            for seed in range(a.seed, a.seed + a.episodes):
                log: dict[str, list] = {r: [] for r in ROBOTS}

                def sink(team, _views, t, log=log) -> None:
                    w, task = team.world, team.task
                    for r in ROBOTS:
                        ee, _ = w.controllers[r].ee_world(w.data)
                        log[r].append((t, ee - task.handle_pos(w, r), float(w.targets[r][3])))

                torch.manual_seed(seed)
                rep = run_rollout("basket_lift", connect, seed=seed, execution_s=a.execution_s, frame_sink=sink)
                scores.append(rep.score)
                for r in ROBOTS:
                    close = next(((t, off) for t, off, grip in log[r] if grip > CLOSED), None)
                    rows[r].append((bool(rep.outcome.get(f"{r}_grasped")), close))
    except ChorusError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in ROBOTS:
        closes = [c for _, c in rows[r] if c is not None]
        offs = np.array([off for _, off in closes]) * 1000 if closes else np.zeros((0, 3))
        print(
            f"{r}: grasped {sum(g for g, _ in rows[r])}/{a.episodes}; first close at "
            f"{np.median([t for t, _ in closes]) if closes else float('nan'):.1f} s (median), hand - handle "
            f"|x| {np.median(np.abs(offs[:, 0])):.0f}, |y| {np.median(np.abs(offs[:, 1])):.0f}, "
            f"z {np.median(offs[:, 2]):+.0f} mm (median over {len(closes)} closes)"
        )
    both = sum(rows["arx"][i][0] and rows["kinova"][i][0] for i in range(a.episodes))
    m, ci = mean_ci(scores)
    print(f"score {m:.2f} ± {ci:.2f} (95%) over {a.episodes}; both grasped {both}; full {scores.count(1.0)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
