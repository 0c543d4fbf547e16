"""The paper's four questions (and Table 1) rerun in simulation under the protocol, resumable.

For each experiment: collect (or reuse) each task's scripted demonstrations, train (or reuse) every
(task, method, seed) model, evaluate every cell (a model under one setting of the evaluation), and cache
each cell as JSON the moment it exists. An interrupted run, rerun with the same command, skips what is
cached; later sessions continue it. Models live under ``<work>/models/<task>/<the method's recipe>/<model hash>/``
(large, not committed); cells under ``<reports>/cache/<task>/<method>/<cell hash>.json`` (small,
committed with the reports), each holding the key it was hashed from (``chorus.eval.protocol``).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from chorus import compute
from chorus.console import console, progress
from chorus.errors import ChorusError
from chorus.eval.methods import Budget, get_method
from chorus.eval.protocol import (
    DEMOS,
    SEEDS,
    SHORT_STREAMS,
    Ablation,
    Experiment,
    Outcome,
    Variant,
    apply_changes,
    cell_key,
    digest,
    model_key,
)
from chorus.runtime.settings import EvalSettings
from chorus.sim.demonstrators import Demonstrators, check_reach_noise


@dataclass(frozen=True)
class HarnessSettings:
    """What the experiments train, where things go, and which cells to fill."""

    reports: Path = Path("reports")
    work: Path = Path("outputs/experiments")  # demonstrations, models, other videos (large; not committed)
    seeds: int = SEEDS  # training seeds per (task, method)
    budget: Budget = field(default_factory=Budget)
    demos: int | None = None  # per task; default the protocol's (60; the three-robot task 34)
    workers: int = 2  # simulation processes while collecting
    #: canonical: one video per task and question (CHORUS, seed 0, first scene), committed with the
    #: reports; all: also every other cell's first rollout, under <work>/videos; none
    videos: Literal["canonical", "all", "none"] = "canonical"
    ablations: bool = True  # also evaluate each question's ablations (same models and scenes)
    tasks: tuple[str, ...] = ()  # fill only these tasks' cells (default: all of the experiment's)
    methods: tuple[str, ...] = ()  # fill only these methods' cells (default: all)
    #: m: collect the demonstrations with DART-style reach noise (``chorus sim collect --reach-noise``);
    #: 0, the protocol's, keeps every cached model's key. Its data, models and cells key apart.
    reach_noise: float = 0.0


# ---------------------------------------------------------------------------------------------- keys
def demos_of(s: HarnessSettings, task: str) -> int:
    return s.demos or DEMOS[task]


def demonstrators_of(s: HarnessSettings, method: str) -> Demonstrators:
    """How a method's demonstrations are collected: its own demonstrators, with the harness's reach noise
    where it has none of its own."""
    d = get_method(method).demonstrators
    return d if d.reach_noise > 0 else dataclasses.replace(d, reach_noise=s.reach_noise)


def models_key(s: HarnessSettings, task: str, method: str, seed: int) -> dict[str, Any]:
    m = get_method(method)
    return model_key(
        task,
        m.recipe,  # a method that trains as another on other data shares its models where the data agree
        seed,
        demos=demos_of(s, task),
        method_settings=m.settings(s.budget),
        min_spread=m.min_spread,
        demonstrators=demonstrators_of(s, method),
    )


@dataclass(frozen=True)
class Cell:
    """One evaluated cell: a (task, method, seed) model under a variant (and perhaps an ablation)."""

    task: str
    method: str
    seed: int
    variant: Variant
    ablation: Ablation | None = None

    def settings(self, base: EvalSettings) -> EvalSettings:
        s = self.variant.settings(base)
        return apply_changes(s, self.ablation.changes) if self.ablation else s

    def key(self, s: HarnessSettings, base: EvalSettings) -> dict[str, Any]:
        return cell_key(models_key(s, self.task, self.method, self.seed), self.settings(base))

    def path(self, s: HarnessSettings, base: EvalSettings) -> Path:
        return s.reports / "cache" / self.task / self.method / f"{digest(self.key(s, base))}.json"

    @property
    def label(self) -> str:
        return self.variant.name + (f" ({self.ablation.name})" if self.ablation else "")


def read_cell(s: HarnessSettings, base: EvalSettings, cell: Cell) -> dict[str, Any] | None:
    p = cell.path(s, base)
    return json.loads(p.read_text()) if p.is_file() else None


def outcomes(cell_json: dict[str, Any]) -> list[Outcome]:
    return [Outcome(cell_json["seed"], e["seed"], e["score"]) for e in cell_json["episodes"]]


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)  # a cell exists whole or not at all


def experiment_cells(exp: Experiment, s: HarnessSettings, *, selected: bool = True) -> list[Cell]:
    """Every cell an experiment reports (``selected``: only the tasks/methods asked for)."""
    out = []
    for task in exp.tasks:
        if selected and s.tasks and task not in s.tasks:
            continue
        for method in exp.methods:
            if not exp.runs(task, method) or (selected and s.methods and method not in s.methods):
                continue
            for seed in range(s.seeds):
                out += [Cell(task, method, seed, v) for v in exp.variants if v.runs(method)]
                if s.ablations:
                    out += [Cell(task, method, seed, exp.variants[0], a) for a in exp.ablations if method in a.methods]
    return out


# -------------------------------------------------------------------------------------------- stages
def ensure_data(s: HarnessSettings, task: str, demonstrators: Demonstrators | None = None) -> Path:
    """A task's demonstrations, collected once (``demonstrators``: default the protocol's with the harness's
    reach noise), in a directory whose name says how."""
    from chorus.data.stats import NORM_STATS_NAME
    from chorus.sim.collect import collect_with_stats
    from chorus.sim.tasks import get_task

    d = Demonstrators(reach_noise=s.reach_noise) if demonstrators is None else demonstrators
    root = s.work / "data" / f"{task}-demos{demos_of(s, task)}-rev{get_task(task).revision}{d.suffix()}"
    if (root / NORM_STATS_NAME).is_file():
        return root
    if root.exists():  # an interrupted collection: start it again
        shutil.rmtree(root)
    collect_with_stats(
        task,
        demos_of(s, task),
        root,
        workers=s.workers,
        seed=0,
        short_streams=SHORT_STREAMS.get(task),
        demonstrators=d,
    )
    return root


def ensure_models(s: HarnessSettings, task: str, method: str, seed: int) -> dict[str, Any]:
    """{robots: {robot: checkpoint}, train_s, key}: trained once, then read from ``models.json``."""
    key = models_key(s, task, method, seed)
    m = get_method(method)
    out = s.work / "models" / task / m.recipe / digest(key)  # where the method it trains as keeps them
    done = out / "models.json"
    if done.is_file():
        return json.loads(done.read_text())
    data = ensure_data(s, task, demonstrators_of(s, method))
    t0 = time.perf_counter()
    # on the torch thread that will also serve the models (chorus.compute)
    budget = m.budget(s.budget)  # what the key says it trains with
    robots = compute.run(m.train, task, data, out, seed, budget)
    info = {"robots": robots, "train_s": time.perf_counter() - t0, "key": key, "data": str(data)}
    _write_json(done, info)
    return info


def video_for(s: HarnessSettings, exp: Experiment, cell: Cell) -> Path | None:
    """Where a cell's first rollout is recorded: the canonical cell of each (question, task) with the
    reports, every other one only with ``--videos all`` (under the work directory)."""
    canonical = cell.method == "chorus" and cell.seed == 0 and cell.ablation is None and cell.variant == exp.variants[0]
    name = f"{exp.name}_{cell.task}_{cell.method}_seed{cell.seed}_{cell.label.replace(' ', '_')}.mp4"
    if s.videos != "none" and canonical:
        return s.reports / "videos" / name
    if s.videos == "all":
        return s.work / "videos" / name
    return None


def evaluate_cell(
    s: HarnessSettings, base: EvalSettings, exp: Experiment, cell: Cell, models: dict[str, Any]
) -> dict[str, Any]:
    from chorus.runtime.evaluate import evaluate, serve_checkpoints

    method = get_method(cell.method)
    settings = cell.settings(base)
    video = video_for(s, exp, cell)
    robots = {r: c for r, c in models["robots"].items() if r not in settings.scripted}

    def load(path: str):
        return method.load(path, noise_scale=settings.noise_scale)

    t0 = time.perf_counter()
    with serve_checkpoints(robots, load) as connect, progress() as bar:
        job = bar.add_task(f"{cell.task} / {cell.method} / seed {cell.seed} / {cell.label}", total=settings.episodes)
        reports = evaluate(cell.task, connect, settings, deployment=method.deployment, video=video,
                           caption=method.label, on_episode=lambda _: bar.advance(job))  # fmt: skip
    episodes = [dataclasses.asdict(r) for r in reports]
    result = {
        "key": cell.key(s, base),
        "task": cell.task,
        "method": cell.method,
        "seed": cell.seed,
        "variant": cell.variant.name,
        "ablation": cell.ablation.name if cell.ablation else None,
        "scores": [e["score"] for e in episodes],
        "successes": sum(1 for e in episodes if e["score"] >= 1.0),
        "eval_s": time.perf_counter() - t0,
        "train_s": models.get("train_s"),
        "video": str(video) if video is not None and video.exists() else None,
        "episodes": episodes,
    }
    _write_json(cell.path(s, base), result)
    return result


def fill_cells(exp: Experiment, s: HarnessSettings, base: EvalSettings) -> int:
    """Train and evaluate every missing cell of an experiment (the tasks and methods asked for) -> how
    many were filled. The report is then regenerated from the cells (``chorus.eval.report``)."""
    for kind, chosen, have in (("task", s.tasks, exp.tasks), ("method", s.methods, exp.methods)):
        bad = sorted(set(chosen) - set(have))
        if bad:
            raise ChorusError(f"{exp.name} has no {kind} {bad} (its {kind}s: {', '.join(have)})")
    check_reach_noise(s.reach_noise)
    t0, filled = time.perf_counter(), 0
    for cell in experiment_cells(exp, s):
        if read_cell(s, base, cell) is not None:
            console.print(f"cached: {cell.task} / {cell.method} / seed {cell.seed} / {cell.label}")
            continue
        models = ensure_models(s, cell.task, cell.method, cell.seed)
        result = evaluate_cell(s, base, exp, cell, models)
        filled += 1
        console.print(
            f"{cell.task} / {cell.method} / seed {cell.seed} / {cell.label}: "
            f"{result['successes']}/{len(result['scores'])} succeeded"
        )
    console.print(f"{exp.name}: {filled} cells filled in {(time.perf_counter() - t0) / 60:.1f} min")
    return filled


def prune(s: HarnessSettings, base: EvalSettings) -> list[Path]:
    """Delete cached cells that no experiment reports at these settings (superseded: git keeps them)."""
    from chorus.eval.protocol import EXPERIMENTS

    wanted = {c.path(s, base) for e in EXPERIMENTS.values() for c in experiment_cells(e, s, selected=False)}
    gone = [p for p in sorted((s.reports / "cache").rglob("*.json")) if p not in wanted]
    for p in gone:
        p.unlink()
    for d in sorted((s.reports / "cache").rglob("*"), reverse=True):
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()
    return gone
