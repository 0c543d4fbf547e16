"""Is what a robot must do at t = 0 in its camera image, and can a vision tower read it out?

From a trained team checkpoint, takes one robot's first frame of every training episode and, as the
target, where the episode's first action chunk ends (ee x, y, normalised as in training). Then:

1. **Policy**: the policy's own chunk end from each of those frames, one shared noise draw, so any spread
   across episodes comes from the observation. The state is the same at t = 0 in every episode, so only
   the images can move it.
2. **Vision tower alone**: a copy of a vision tower (the checkpoint's, or ``--tower CKPT``'s) with a linear
   head on its flattened patch features, trained (Adam, full batch) to regress the target from the
   ``--camera`` image of the first 75 % of episodes, tested on the rest.

If (2) fits and generalises but (1) does not move, the information is in the image and a tower can extract
it; the policy has not learned to (docs/experiments.md, the YAM tasks):

    python scripts/vision_probe.py CHECKPOINT yam [--camera top] [--steps 300] [--tower CKPT]
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from chorus.errors import ChorusError
from chorus.models.inputs import image_to_model, inputs_for_checkpoint
from chorus.models.pi05 import Pi05Model
from chorus.training.checkpoints import load_policy_model, read_train_config
from chorus.training.data import build_data

EE_XY = slice(3, 5)  # ee_x, ee_y in the sim embodiments' action layouts (after the 3 base dims)


def first_frames(ckpt: Path, robot: str) -> list[dict]:
    """Training tuples at frame 0 of ``robot``, one per episode."""
    cfg, model_cfg = read_train_config(ckpt)
    data = build_data(cfg, Path(cfg.data.path), model_cfg.action_horizon)
    return [data.train[int(i)] for i in data.train.at_frame(robot, 0)]


def policy_spread(model: Pi05Model, ckpt: Path, items: list[dict]) -> np.ndarray:
    """(N, 2) chunk ends the policy plans from each first frame, one shared noise draw."""
    model.eval()
    inputs = inputs_for_checkpoint(ckpt, model.config)
    obs = inputs.observation(default_collate(items))
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(1, model.config.action_horizon, model.config.action_dim, generator=g)
    actions = model.sample_actions(obs, noise=noise.expand(len(items), -1, -1).contiguous())  # (N, H, 32)
    return actions[:, -1, EE_XY].float().numpy()


def tower_probe(model: Pi05Model, images: torch.Tensor, target: torch.Tensor, steps: int) -> list[tuple]:
    """Train a copy of ``model``'s tower + a linear head on 75 % of the images; -> [(step, train mse, test mse)]."""
    tower = copy.deepcopy(model.vision).float().train()
    x = image_to_model(images, tower.cfg.image_size)  # (N, 3, S, S)
    n = max(1, int(0.75 * len(x)))
    torch.manual_seed(0)  # the head's initialisation, whatever was loaded before
    head = torch.nn.Linear(tower.cfg.width * tower.cfg.num_tokens, target.shape[1])
    opt = torch.optim.Adam([*tower.parameters(), *head.parameters()], lr=1e-3)
    rows = []
    for s in range(steps + 1):
        loss = (head(tower(x[:n]).flatten(1)) - target[:n]).square().mean()
        if s % max(1, steps // 6) == 0 or s == steps:
            with torch.no_grad():
                test = (head(tower(x[n:]).flatten(1)) - target[n:]).square().mean()
            rows.append((s, loss.item(), test.item()))
        if s < steps:
            opt.zero_grad()
            loss.backward()
            opt.step()
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("robot")
    ap.add_argument("--camera", default="top", help="the image slot the tower probe reads")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--tower", type=Path, default=None, help="take the vision tower from this checkpoint")
    a = ap.parse_args()
    torch.manual_seed(0)
    try:
        items = first_frames(a.checkpoint, a.robot)
        if len(items) < 8:
            raise ChorusError(f"only {len(items)} training episodes of '{a.robot}': too few to probe")
        if a.camera not in items[0]["images"]:
            raise ChorusError(f"no image slot '{a.camera}' (slots: {sorted(items[0]['images'])})")
        target = torch.stack([it["actions"][-1, EE_XY] for it in items]).float()  # (N, 2)
        model, _ = load_policy_model(a.checkpoint)
        with torch.no_grad():
            planned = policy_spread(model, a.checkpoint, items)
        images = torch.stack([it["images"][a.camera] for it in items])  # (N, H, W, 3) uint8
        tower_of = load_policy_model(a.tower)[0] if a.tower is not None else model
        rows = tower_probe(tower_of, images, target, a.steps)
    except ChorusError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{len(items)} episodes; first chunk's end (x, y), normalised:")
    print(f"  demonstrations: std {np.round(target.std(0).numpy(), 3)}")
    print(f"  policy (one noise draw): std {np.round(planned.std(0), 3)}")
    print(f"vision tower + linear head on '{a.camera}' (target variance {target.var(0).mean().item():.3f}):")
    for s, tr, te in rows:
        print(f"  step {s:4d}: train mse {tr:.4f}, test mse {te:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
