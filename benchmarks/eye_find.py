"""Can a vision tower learn where the object is? The reach ball at t = 0, regressed from the head view.

    python benchmarks/eye_find.py [--robot arx] [--object-scale 2] [--train 30] [--test 30]
                                  [--steps 300 1000] [--threads 2] [--out benchmarks/results/eye_find.json]

For each candidate eye (a fresh tiny tower, the tower of a checkpoint, and a small strided CNN as a
reference from outside π0.5), trained alone with a linear head on its output tokens to regress the ball's
(x, y) in the robot's arm frame (`SoloTask.look_target`) from the robot's head camera (`top`) at t = 0:
`--train` pretraining reach scenes (seeds 0..), full batch, Adam 1e-3, 4 px random shifts, then R² per
axis on those scenes and on `--test` new ones (seeds 5000..). Every candidate sees the same images in the
same order. It asks what the policy's eye can learn to see, apart from whether the policy reads it
(`chorus eval probe` asks that). Prints a table and writes JSON.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from rich.console import Console
from torch import Tensor, nn

from chorus.models import Pi05Model, get_model_config
from chorus.models.inputs import image_to_model
from chorus.models.weights import load_pretrained
from chorus.sim.pretrain import SoloTask
from chorus.sim.solo_scene import SoloScene
from chorus.sim.tasks import TaskConfig
from chorus.sim.team import SimTeam
from chorus.training.data import random_shift
from common import args_dict, machine, save, table

SHIFT = 4  # px, as the tiny presets' augment_shift


@dataclass(frozen=True)
class Args:
    robot: str = "arx"  # kinova, arx or yam
    object_scale: float = 2.0  # the ball's size (SoloScene.object_scale)
    train: int = 30  # training scenes (seeds 0..)
    test: int = 30  # new scenes (seeds 5000..)
    steps: tuple[int, ...] = (300, 1000)  # optimizer steps per trial (a fresh eye each)
    #: eyes: "fresh:<model config>" (its tower, freshly initialised), a checkpoint directory (its tower), "cnn"
    eyes: tuple[str, ...] = ("fresh:pi05_tiny", "fresh:pi05_tiny_stem", "cnn")
    threads: int = 2
    seed: int = 0
    out: Path = Path("benchmarks/results/eye_find.json")


def views(robot: str, seeds: range, scale: float) -> tuple[Tensor, Tensor]:
    """-> head views (N, 64, 64, 3) uint8 and ball places (N, 2) in the arm frame, m."""
    images, places = [], []
    for s in seeds:
        team = SimTeam(SoloTask(robot, "reach", TaskConfig((64, 64)), SoloScene(object_scale=scale)), seed=s)
        try:
            images.append(team.handles[robot].observe()["images"]["top"])
            places.append(team.task.look_target(team.world, robot)[:2])
        finally:
            team.close()
    return torch.from_numpy(np.stack(images)), torch.tensor(np.stack(places), dtype=torch.float32)


def make_eye(name: str) -> nn.Module:
    """A module (B, 3, 64, 64) -> (B, F)."""
    if name == "cnn":
        layers: list[nn.Module] = []
        for c_in, c_out in ((3, 32), (32, 64), (64, 64), (64, 64)):
            layers += [nn.Conv2d(c_in, c_out, 3, 2, 1), nn.ReLU()]
        return nn.Sequential(*layers, nn.Flatten())
    if name.startswith("fresh:"):
        tower = Pi05Model(get_model_config(name[6:])).vision
    else:
        tower = load_pretrained(name)[0].vision

    class Flat(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.tower = tower

        def forward(self, x: Tensor) -> Tensor:
            return self.tower(x).flatten(1)  # (B, tokens · width)

    return Flat()


def shifted(x: Tensor, g: torch.Generator) -> Tensor:
    """(N, H, W, 3) uint8 -> the model's (N, 3, 64, 64), all shifted by one random offset of up to SHIFT px
    (training's augmentation, ``random_shift``, with one offset for the whole batch)."""
    offsets = torch.randint(0, 2 * SHIFT + 1, (2,), generator=g).expand(len(x), 1, 2)  # (N, 1 camera, 2)
    return image_to_model(random_shift({"top": x}, SHIFT, offsets)["top"], 64)


def r2(pred: Tensor, y: Tensor) -> list[float]:
    return (1 - (pred - y).square().mean(0) / (y - y.mean(0)).square().mean(0)).tolist()


def trial(name: str, steps: int, data: dict[str, Tensor], seed: int) -> dict:
    torch.manual_seed(seed)
    eye = make_eye(name)
    x, y = data["train_x"], data["train_y"]  # x: (N, H, W, 3) uint8
    mu, sd = y.mean(0), y.std(0)
    seen, new_x = image_to_model(x, 64), image_to_model(data["test_x"], 64)
    with torch.no_grad():
        head = nn.Linear(eye(seen[:1]).shape[1], 2)
    opt = torch.optim.Adam([*eye.parameters(), *head.parameters()], 1e-3)
    g = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        loss = (head(eye(shifted(x, g))) - (y - mu) / sd).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    seconds = time.perf_counter() - t0
    with torch.no_grad():
        fit = r2(head(eye(seen)) * sd + mu, y)
        new = r2(head(eye(new_x)) * sd + mu, data["test_y"])
    return {"eye": name, "steps": steps, "train_r2": fit, "new_r2": new, "seconds": seconds}


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    console = Console()
    train_x, train_y = views(args.robot, range(args.train), args.object_scale)
    test_x, test_y = views(args.robot, range(5000, 5000 + args.test), args.object_scale)
    data = {"train_x": train_x, "train_y": train_y, "test_x": test_x, "test_y": test_y}
    rows = [trial(e, n, data, args.seed) for e in args.eyes for n in args.steps]
    t = table(
        f"learning where the reach ball is ({args.robot}, scale {args.object_scale:g}, {args.train} scenes)",
        "eye", "steps", "R² x, y: training scenes", "R² x, y: new scenes", "s",
    )  # fmt: skip
    for r in rows:
        t.add_row(
            r["eye"], str(r["steps"]), ", ".join(f"{v:.2f}" for v in r["train_r2"]),
            ", ".join(f"{v:.2f}" for v in r["new_r2"]), f"{r['seconds']:.0f}",
        )  # fmt: skip
    console.print(t)
    return save({"args": args_dict(args), "machine": machine(), "rows": rows}, args.out, console)


if __name__ == "__main__":
    main(tyro.cli(Args))
