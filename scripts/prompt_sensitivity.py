"""How much a shared policy's chunk depends on its robot prompt.

For scenes ``--seed``.. of a task, at t = 0 s and t = 2 s of an idle team, each robot's own observation is
sent twice with the same flow noise: once with its own prompt, once with its teammate's identity in front.
Prints, per robot, the mean |difference| of the two chunks over the robot's own action dims, beside the
mean |difference| of two noise draws under its own prompt (normalised units, before un-normalising). A
prompt difference near the noise's says the model tells the robots apart by their pictures and states,
not by the prompt — the numbers in docs/experiments.md's YAM section:

    python scripts/prompt_sensitivity.py CHECKPOINT --task tape_measure [--scenes 6] [--seed 1000]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from chorus.data.team import team_prompt
from chorus.errors import ChorusError
from chorus.policy import Policy, Query
from chorus.sim.tasks import get_task
from chorus.sim.tasks.base import TaskConfig
from chorus.sim.team import SimTeam


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--task", required=True)
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1000)
    a = ap.parse_args()
    try:
        policy = Policy.load(a.checkpoint)
        cards = policy.robots
        if len(cards) < 2:
            raise ChorusError("this checkpoint serves one robot: pass a CHORUS checkpoint trained on the whole team")
        task = get_task(a.task)
        if {p.name for p in task.robots()} != set(cards):
            raise ChorusError(
                f"the checkpoint serves {sorted(cards)} but task '{a.task}' has "
                f"{sorted(p.name for p in task.robots())}: pass the task it was trained on"
            )
        cam = next(iter(next(iter(cards.values())).spec.cameras))
        cfg = policy.model.config
        swap: dict[str, list[float]] = {r: [] for r in cards}
        draws: dict[str, list[float]] = {r: [] for r in cards}
        names = list(cards)
        for seed in range(a.seed, a.seed + a.scenes):
            team = SimTeam(get_task(a.task, TaskConfig((cam.height, cam.width))), seed=seed)
            try:
                for t in (0.0, 2.0):
                    team.advance_to(t)
                    for r in names:
                        other = names[(names.index(r) + 1) % len(names)]
                        seen = team.handles[r].observe()
                        item = policy.prepare(Query(r, {"images": seen["images"], "state": seen["state"]}))
                        swapped = dict(item, prompt=team_prompt(cards[other].identity, cards[r].task))
                        g = torch.Generator().manual_seed(seed)
                        n1 = torch.randn((1, cfg.action_horizon, cfg.action_dim), generator=g)
                        n2 = torch.randn(n1.shape, generator=g)
                        c = policy.sample([item, swapped, item], noise=torch.cat([n1, n1, n2]))
                        m = cards[r].spec.action_dim
                        swap[r].append(float(np.abs(c[0, :, :m] - c[1, :, :m]).mean()))
                        draws[r].append(float(np.abs(c[0, :, :m] - c[2, :, :m]).mean()))
            finally:
                team.close()
    except ChorusError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in names:
        print(
            f"{r}: |own prompt - teammate's prompt| {np.mean(swap[r]):.3f}; "
            f"|two noise draws| {np.mean(draws[r]):.3f} (normalised, {len(swap[r])} queries)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
