"""Which vision tower for the tiny configuration: cue read-out against training cost, side by side.

    python benchmarks/vision_sweep.py [--episodes 3] [--batch-size 32] [--repeats 9] [--threads 2] [--draws 4]
                                      [--out benchmarks/results/vision_sweep.json]

For each candidate (camera size in px, patch size in px, and optionally a convolutional stem's channels
ahead of the patch conv, as `pi05_tiny_stem` has; the tiny tower's widths otherwise):
  * cue read-out: the cue audit (`chorus.sim.cues`) of every task's cues at that image and patch size
    (a stem sees the same patch grid, so it shares its grid's audit),
    on the same scripted scenes — the share of (cue, scene) pairs whose event changes at least
    MIN_PATCHES patches of one of the waiting robot's cameras, and the median number of changed patches;
  * training cost: one training step of every weight of `pi05_tiny` with that tower (flow-matching loss,
    backward, AdamW; two cameras, batch 32, H = 50, 4 noise draws as the tiny presets train), on this CPU,
    the candidates' steps interleaved in one run, as a ratio to the first (today's 64 px / 16 px).
Prints a table and writes JSON.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from rich.console import Console

from chorus.models import Pi05Model, get_model_config
from chorus.models.config import VisionConfig
from chorus.sim.cues import audit
from chorus.sim.tasks import list_tasks
from common import args_dict, machine, save, table
from model import fake_batch

CANDIDATES = ((64, 16), (64, 8), (96, 16), (128, 16))  # (image px, patch px); (64, 16) is pi05_tiny today
Candidate = tuple[int, int, tuple[int, ...]]  # image px, patch px, stem channels (() for none)


@dataclass(frozen=True)
class Args:
    episodes: int = 3  # scripted scenes per task for the audit
    batch_size: int = 32
    repeats: int = 9  # timed steps per candidate (median), interleaved across candidates
    threads: int = 2
    draws: int = 4  # noise draws per tuple (the tiny presets' setting)
    candidates: tuple[tuple[int, int], ...] = CANDIDATES  # (image px, patch px); the first is the reference
    #: one more candidate: the first one's image and patch through a stem of these channels (() for none)
    stem: tuple[int, ...] = (24, 48, 96)
    out: Path = Path("benchmarks/results/vision_sweep.json")


def candidates(args: Args) -> list[Candidate]:
    out: list[Candidate] = [(image, patch, ()) for image, patch in args.candidates]
    if args.stem:
        out.append((*args.candidates[0], tuple(args.stem)))
    return out


def config_for(image: int, patch: int, stem: tuple[int, ...] = ()):
    base = get_model_config("pi05_tiny")
    v: VisionConfig = dataclasses.replace(base.vision, image_size=image, patch_size=patch, stem=stem)
    return dataclasses.replace(base, vision=v)


def step_times(args: Args) -> dict[Candidate, float]:
    """Median ms of one training step per candidate, the candidates' steps interleaved (one warm-up each),
    so every candidate meets the same machine."""
    steps = {}
    for image, patch, stem in candidates(args):
        torch.manual_seed(0)
        cfg = config_for(image, patch, stem)
        model = Pi05Model(cfg)
        batch = fake_batch(cfg, args.batch_size, 2)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def step(model=model, batch=batch, opt=opt) -> None:
            opt.zero_grad(set_to_none=True)
            model.compute_loss(batch, noise_draws=args.draws).mean().backward()
            opt.step()

        step()
        steps[(image, patch, stem)] = step
    times: dict[Candidate, list[float]] = {k: [] for k in steps}
    for _ in range(args.repeats):
        for k, step in steps.items():
            t = time.perf_counter()
            step()
            times[k].append((time.perf_counter() - t) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def readout(image: int, patch: int, episodes: int) -> dict:
    results = [r for t in list_tasks() for r in audit(t, episodes=episodes, seed=0, image_size=image, patch=patch)]
    happened = [r for r in results if r.t is not None]
    return {
        "pairs": len(results),
        "passed": sum(r.passed for r in results),
        "median_patches": statistics.median(r.best_patches for r in happened) if happened else 0,
        "failing": sorted({r.cue.label for r in results if not r.passed}),
    }


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    console = Console()
    rows, audits = [], {}
    for image, patch, stem in candidates(args):
        if (image, patch) not in audits:
            audits[(image, patch)] = readout(image, patch, args.episodes)
        tokens = (image // patch) ** 2
        rows.append({"image": image, "patch": patch, "stem": list(stem), "tokens_per_camera": tokens,
                     **audits[(image, patch)]})  # fmt: skip
    times = step_times(args)
    ref = times[candidates(args)[0]]
    t = table(
        "tiny vision tower: cue read-out vs training cost",
        "camera px", "patch px", "tokens / camera", "cues passing", "median patches", "step ms", "vs the first",
    )  # fmt: skip
    for r in rows:
        r["step_ms"] = times[(r["image"], r["patch"], tuple(r["stem"]))]
        r["step_vs_first"] = r["step_ms"] / ref
        patch = f"{r['patch']}" + (f" + stem {r['stem']}" if r["stem"] else "")
        t.add_row(
            str(r["image"]), patch, str(r["tokens_per_camera"]), f"{r['passed']}/{r['pairs']}",
            f"{r['median_patches']:g}", f"{r['step_ms']:.0f}", f"{r['step_vs_first']:.2f}x",
        )  # fmt: skip
    console.print(t)
    for r in rows:
        if r["failing"]:
            console.print(f"{r['image']} px / {r['patch']} px: failing {', '.join(r['failing'])}")
    return save({"args": args_dict(args), "machine": machine(), "rows": rows}, args.out, console)


if __name__ == "__main__":
    main(tyro.cli(Args))
