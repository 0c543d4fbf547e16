"""Does a policy's first plan depend on the scene? Where one robot's first action chunk ends, per scene.

Loads a checkpoint (no server), builds ``--scenes`` unseen scenes of a task from ``--seed`` and, from each
scene's t = 0 observation of ``--robot``, samples ``--draws`` chunks (torch seeded 0..draws-1, so every
scene meets the same noise). Prints, per scene, where the chunk's last end-effector target lies (x, y in the
robot's arm-mount frame: mean and std over the draws) and then the spread of those means across scenes
against the spread within a scene. A policy that sees where the object is moves its plan with the scene;
one that does not gives the same mean everywhere; the same draws with every camera black show how much the
images move the plan at all (docs/experiments.md, the YAM tasks):

    python scripts/first_plan_spread.py CHECKPOINT tape_measure yam [--scenes 6] [--seed 1000] [--draws 8]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from chorus.errors import ChorusError
from chorus.policy import Policy
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.team import SimTeam

EE_XY = slice(3, 5)  # ee_x, ee_y in the sim embodiments' action layouts (after the 3 base dims)


def _chunk_ends(policy: Policy, robot: str, query: dict, draws: int) -> np.ndarray:
    """(draws, 2): the last action's (x, y) of ``draws`` chunks, torch seeded 0..draws-1."""
    ends = []
    for k in range(draws):
        torch.manual_seed(k)
        ends.append(policy.infer(robot, query)[-1, EE_XY])  # (H, D) -> (2,)
    return np.stack(ends)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("task")
    ap.add_argument("robot")
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--draws", type=int, default=8)
    a = ap.parse_args()
    try:
        policy = Policy.load(a.checkpoint)
        if a.robot not in policy.robots:
            raise ChorusError(f"the policy knows no robot '{a.robot}' (robots: {sorted(policy.robots)})")
        hw = policy.robots[a.robot].spec.cameras[0]
        means, stds, blind_moves = [], [], []
        for seed in range(a.seed, a.seed + a.scenes):
            team = SimTeam(get_task(a.task, TaskConfig((hw.height, hw.width))), seed=seed)
            try:
                if a.robot not in team.handles:
                    raise ChorusError(f"task '{a.task}' has no robot '{a.robot}' (robots: {sorted(team.handles)})")
                obs = team.handles[a.robot].observe()
            finally:
                team.close()
            query = {"images": obs["images"], "state": obs["state"]}
            blind = {"images": {k: np.zeros_like(v) for k, v in obs["images"].items()}, "state": obs["state"]}
            e, b = _chunk_ends(policy, a.robot, query, a.draws), _chunk_ends(policy, a.robot, blind, a.draws)
            means.append(e.mean(0))
            stds.append(e.std(0))
            blind_moves.append(float(np.linalg.norm(e.mean(0) - b.mean(0))))
            print(
                f"scene {seed}: chunk end x, y = {np.round(e.mean(0), 3)} m, std over draws {np.round(e.std(0), 3)}; "
                f"with every camera black it moves {blind_moves[-1] * 100:.1f} cm"
            )
    except ChorusError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    m = np.stack(means)
    print(
        f"across scenes: std of the means {np.round(m.std(0), 3)} m; mean std within a scene "
        f"{np.round(np.stack(stds).mean(0), 3)} m; black cameras move it {np.mean(blind_moves) * 100:.1f} cm on average"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
