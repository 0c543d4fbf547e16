"""`chorus demo` / `make demo`: the main job, end to end, on the embedded default.

1. scripted demonstrations of the two-robot ``basket_lift`` task (ARX-like + Kinova-like, 10 Hz), one
   LeRobot v3 dataset per robot, and their per-robot norm stats;
2. LoRA finetuning of the pretrained tiny backbone (``assets/pi05_tiny_base``; pretrained here first if
   it is missing, which takes about an hour on two cores);
3. the policy server on localhost, one client per robot (the robot-side package), decentralized
   rollouts on unseen scenes, each robot at its own rate seeing only its own cameras;
4. a results table, ``results.json``, a video of the first rollout and ``report.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chorus import compute
from chorus.console import console, progress, table
from chorus.errors import ChorusError
from chorus.runtime.settings import EvalSettings

MARKER = ".chorus-demo"


@dataclass(frozen=True)
class DemoSettings:
    out: Path = Path("outputs/demo")
    episodes: int = 100  # scripted demonstrations
    steps: int = 1200  # LoRA finetuning steps
    workers: int = 2  # simulation processes while collecting
    base: Path = Path("assets/pi05_tiny_base")
    task: str = "basket_lift"
    seed: int = 0  # demonstrations use seeds seed..
    pretrain_episodes_per_task: int = 40  # only when the base has to be pretrained
    #: the evaluation: the library's defaults, as the reports measure (30 unseen scenes, a third with
    #: distractors, deterministic sampling, the gripper dead band)
    eval: EvalSettings = field(default_factory=EvalSettings)


def _prepare(out: Path) -> None:
    if out.exists():
        if not (out / MARKER).exists():
            raise ChorusError(f"{out}: exists and was not written by `chorus demo`; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / MARKER).write_text("written by chorus demo; safe to delete\n")


@contextlib.contextmanager
def _stage(name: str, timings: dict[str, float]) -> Iterator[None]:
    """Print the stage's number and name; record its wall time in ``timings``."""
    console.print(f"[bold]{len(timings) + 1}. {name}[/]")
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = time.perf_counter() - t0


def _collect(task: str, episodes: int, out: Path, workers: int, seed: int) -> dict[str, Any]:
    from chorus.sim.collect import collect_with_stats

    report = collect_with_stats(task, episodes, out, workers=workers, seed=seed)
    console.print(f"   {report.kept} demonstrations kept of {report.attempts} tried -> {out}")
    return {"kept": report.kept, "attempts": report.attempts}


def ensure_base(settings: DemoSettings) -> Path:
    """The pretrained tiny base: the cached checkpoint, or pretrain it (corpus + `pretrain_tiny`) and cache it."""
    from chorus.training.checkpoints import COMPLETE, export_checkpoint

    base = settings.base
    if (base / COMPLETE).exists():
        return base
    if base.exists():
        raise ChorusError(f"{base}: exists but is not a complete checkpoint; remove it to pretrain a new base")
    console.print(f"[yellow]no pretrained base at {base}: pretraining one first (about an hour on two cores)[/]")
    from chorus.data.corpus import SoloCorpus
    from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
    from chorus.sim.pretrain import collect_pretrain
    from chorus.training.presets import get_preset
    from chorus.training.trainer import train

    corpus = settings.out / "pretrain_data"
    with progress() as bar:
        job = bar.add_task("collecting the single-robot corpus", total=None)
        n = settings.pretrain_episodes_per_task
        collect_pretrain(corpus, episodes_per_task=n, progress=lambda *_: bar.advance(job))
    save_stats(corpus / NORM_STATS_NAME, compute_team_stats(SoloCorpus(corpus)))
    cfg = get_preset("pretrain_tiny")
    cfg = dataclasses.replace(
        cfg, exp_name="base", runs_dir=str(settings.out / "runs"), data=dataclasses.replace(cfg.data, path=str(corpus))
    )
    result = compute.run(train, cfg)
    export_checkpoint(result.run, base)
    return base


def run_demo(settings: DemoSettings = DemoSettings()) -> dict[str, Any]:
    from chorus.eval.methods import load_policy
    from chorus.eval.stats import wilson
    from chorus.runtime.evaluate import evaluate, serve_checkpoints
    from chorus.runtime.rollout import mean_ci, write_results
    from chorus.sim.tasks import get_task
    from chorus.training.presets import shortened_finetune
    from chorus.training.trainer import train

    get_task(settings.task)
    for name in ("episodes", "steps", "workers"):
        if getattr(settings, name) < 1:
            raise ChorusError(f"--{name} must be at least 1")
    ev = settings.eval
    out = settings.out
    _prepare(out)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    with _stage("pretrained base", timings):
        base = ensure_base(settings)
        console.print(f"   {base}")
    with _stage(f"scripted demonstrations of {settings.task}", timings):
        collected = _collect(settings.task, settings.episodes, out / "data", settings.workers, settings.seed)
    with _stage("LoRA finetuning", timings):
        cfg = shortened_finetune(
            settings.task, data=out / "data", runs_dir=out / "runs", exp_name="demo", steps=settings.steps, init=base
        )
        result = compute.run(train, cfg)  # the thread that serves it next (chorus.compute)
        console.print(f"   {result.steps} steps, final loss {result.final_loss:.4f}, checkpoint {result.checkpoint}")
    with (
        _stage("serving + decentralized rollouts", timings),
        serve_checkpoints(result.run, lambda p: load_policy(p, noise_scale=ev.noise_scale)) as connect,
        progress() as bar,
    ):
        job = bar.add_task(f"rollouts {settings.task}", total=ev.episodes)
        reports = evaluate(settings.task, connect, ev, video=out / "rollout.mp4", on_episode=lambda _: bar.advance(job))
    total = time.perf_counter() - t0
    mean, ci = mean_ci([r.score for r in reports])
    successes = sum(1 for r in reports if r.score >= 1.0)
    lo, hi = wilson(successes, len(reports))
    t = table(f"decentralized CHORUS on {settings.task}", "seed", "score", "outcome")
    for r in reports:
        t.add_row(str(r.seed), f"{r.score:.1f}", " ".join(f"{k}={int(v)}" for k, v in r.outcome.items()))
    console.print(t)
    console.print(
        f"success {successes}/{len(reports)} ({successes / len(reports):.2f}, Wilson 95 % [{lo:.2f}, {hi:.2f}]); "
        f"mean half-credit score {mean:.2f} ± {ci:.2f}; {total / 60:.1f} min in all"
    )
    meta = {"task": settings.task, "checkpoint": str(result.checkpoint), "settings": _jsonable(settings)}
    write_results(out / "results.json", {**meta, "timings_s": timings, "total_s": total}, reports)
    if (result.run / "loss_curve.png").exists():
        shutil.copy(result.run / "loss_curve.png", out / "loss_curve.png")
    summary = {
        "success": successes / len(reports),
        "success_interval": [lo, hi],
        "mean_score": mean,
        "ci95": ci,
        "scores": [r.score for r in reports],
        "timings_s": timings,
        "total_s": total,
        "collected": collected,
        "final_loss": result.final_loss,
        "val": result.val,
    }
    write_report(out / "report.md", settings, summary, reports)
    console.print(f"report: {out / 'report.md'}; video: {out / 'rollout.mp4'}")
    return summary


def _jsonable(settings: DemoSettings) -> dict[str, Any]:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(settings).items()}


def _execution_s(s: DemoSettings) -> float:
    from chorus.sim.tasks import get_task

    return s.eval.execution_s if s.eval.execution_s is not None else get_task(s.task).execution_s


def write_report(path: Path, s: DemoSettings, summary: dict[str, Any], reports) -> None:
    ev = s.eval
    lo, hi = summary["success_interval"]
    lines = [
        f"# CHORUS demo: {s.task}",
        "",
        f"Decentralized CHORUS succeeds in **{summary['success']:.2f}** of {len(reports)} rollouts on unseen "
        f"scenes (Wilson 95 % interval [{lo:.2f}, {hi:.2f}]; {ev.distractor_episodes} with distractors); its "
        f"mean half-credit score is {summary['mean_score']:.2f} ± {summary['ci95']:.2f}. Every robot ran its own "
        "client at its own rate and saw only its own cameras.",
        "",
        "| stage | minutes |",
        "|---|---|",
        *[f"| {k} | {v / 60:.1f} |" for k, v in summary["timings_s"].items()],
        f"| **total** | **{summary['total_s'] / 60:.1f}** |",
        "",
        f"- demonstrations: {summary['collected']['kept']} kept of {summary['collected']['attempts']} scripted "
        f"(seeds {s.seed}..)",
        f"- finetuning: LoRA on `{s.base}`, {s.steps} steps, final training loss {summary['final_loss']:.4f}; "
        "validation loss per robot " + ", ".join(f"{k} {v:.4f}" for k, v in summary["val"].items()),
        f"- evaluation: the library's defaults (`EvalSettings`): scenes from seed {ev.seed} (clean) and "
        f"{ev.distractor_seed} (distractors); the first {_execution_s(s):g} s of every chunk executed; sampling "
        f"noise scale {ev.noise_scale:g} (0: deterministic chunks; 1 is π0.5's sampling: `--eval.noise-scale`); "
        f"gripper dead band {ev.gripper_open_below:g} (`--eval.gripper-open-below`)",
        f"- command: `make demo` (`chorus demo --episodes {s.episodes} --steps {s.steps} --workers {s.workers}`)",
        "",
        "| seed | distractors | score | outcome |",
        "|---|---|---|---|",
        *[
            f"| {r.seed} | {'yes' if r.distractors else ''} | {r.score:.1f} | "
            f"{' '.join(f'{k}={int(v)}' for k, v in r.outcome.items())} |"
            for r in reports
        ],
        "",
        "Video of the first rollout: `rollout.mp4` (overview | each robot's own top and wrist views). "
        "Training loss: `loss_curve.png`. Raw results: `results.json`.",
        "",
    ]
    path.write_text("\n".join(lines))
    (path.parent / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
