"""The paper's four questions (and Table 1) rerun in simulation, resumable.

For each experiment: collect (or reuse) each task's scripted demonstrations, train (or reuse) every
(task, method, seed) model, evaluate every (task, method, seed, protocol) cell with decentralized
rollouts, and cache each cell's result as JSON as soon as it exists. An interrupted run, rerun with
the same command, skips what is cached; later sessions continue it. Models live under
``<work>/models/<task>/<method>/<budget>/seed<k>/`` (large, not committed); results under
``<reports>/cache/<task>/<method>/<budget>/seed<k>/<protocol>.json`` (small, committed with the reports),
where ``<budget>`` = ``steps<N>-demos<M>`` (``-rev<R>`` appended once the task's demonstrator changed).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from chorus.console import console, progress
from chorus.errors import ChorusError, did_you_mean
from chorus.experiments.methods import Budget, get_method

#: Demonstrations per task (the paper collected 25-45; the three-robot count is the paper's, with the
#: Kinova's stream cut short in 16 of the 34, as its door-opening data was partly lost).
DEMOS = {"basket_lift": 60, "handover": 60, "tape_measure": 60, "three_robot_transport": 34}
SHORT_STREAMS = {"three_robot_transport": {"kinova": 16 / 34}}
EVAL_SEED = 1000  # clean evaluation scenes: seeds 1000..; with distractors: 2000..
DISTRACTOR_SEED = 2000


@dataclass(frozen=True)
class Protocol:
    """How a cell is evaluated."""

    name: str
    episodes: int
    distractor_episodes: int = 0  # of ``episodes``, this many with distractors
    perturb: str | None = None
    scripted: tuple[str, ...] = ()  # teammates driven by the scripted operator


def standard(rollouts: int) -> tuple[Protocol, ...]:
    """The paper's evaluation: 10-18 rollouts, a third of them with distractors."""
    return (Protocol("standard", rollouts, distractor_episodes=rollouts // 3),)


def perturbation(rollouts: int) -> tuple[Protocol, ...]:
    """Q2: the scripted YAM shifts the book left or right; the Kinova runs the policy (10 + 10 trials)."""
    return tuple(Protocol(f"perturb_{side}", rollouts, perturb=side, scripted=("yam",)) for side in ("left", "right"))


@dataclass(frozen=True)
class Experiment:
    name: str
    question: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    protocols: Callable[[int], tuple[Protocol, ...]]
    only: dict[str, tuple[str, ...]] = field(default_factory=dict)  # method -> the tasks it runs on (default all)

    def runs(self, task: str, method: str) -> bool:
        return task in self.only.get(method, self.tasks)


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment(
            "q1",
            "Does a pretrained backbone help over a from-scratch decentralized diffusion policy?",
            ("basket_lift", "tape_measure", "handover"),
            ("chorus", "wo_ws", "diffusion"),
            standard,
        ),
        Experiment(
            "q2",
            "Does weight sharing make a robot react better to its teammate (handover under perturbation)?",
            ("handover",),
            ("chorus", "wo_ws"),
            perturbation,
        ),
        Experiment(
            "q3",
            "How does CHORUS compare with a centralized VLA conditioned on the whole team?",
            ("basket_lift", "tape_measure", "handover"),
            ("chorus", "centralized_down", "centralized_up"),
            standard,
            only={"centralized_up": ("handover",)},  # the paper compares both rate reconciliations there (App. C)
        ),
        Experiment(
            "q4",
            "Does the same recipe scale to a three-robot team?",
            ("three_robot_transport",),
            ("chorus",),
            standard,
        ),
    )
}
ALL = (*EXPERIMENTS, "table1")


def get_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise ChorusError(f"unknown experiment '{name}'{did_you_mean(name, ALL)}; experiments: {', '.join(ALL)}")
    return EXPERIMENTS[name]


@dataclass(frozen=True)
class HarnessSettings:
    reports: Path = Path("reports")
    work: Path = Path("outputs/experiments")  # demonstrations and models (large; not committed)
    seeds: int = 1
    rollouts: int = 10
    budget: Budget = field(default_factory=Budget)
    demos: int | None = None  # per task; default DEMOS
    workers: int = 2
    videos: bool = True  # a video of each (task, method)'s first rollout
    tasks: tuple[str, ...] = ()  # fill only these tasks' cells (default: all of the experiment's)
    methods: tuple[str, ...] = ()  # fill only these methods' cells (default: all)
    gripper_open_below: float = 0.0  # every executor's gripper dead band (ChunkExecutor.open_below); 0 = off
    noise_scale: float = 1.0  # every policy's sampling noise scale (1: standard; 0: deterministic chunks)


# ------------------------------------------------------------------------------------------------ cache
def demos_tag(s: HarnessSettings, task: str) -> str:
    """``demos<M>``, with ``-rev<R>`` for a task whose scripted demonstrator is at revision R > 1."""
    from chorus.sim.tasks import get_task

    rev = get_task(task).revision
    return f"demos{s.demos or DEMOS[task]}" + (f"-rev{rev}" if rev > 1 else "")


def budget_tag(s: HarnessSettings, task: str, method: str) -> str:
    """Cells and models are cached per budget: a run with more steps, other demonstrations, a changed
    demonstrator or another normalisation floor (``-floor<F>`` when the task's preset is not at π0.5's
    default) never reuses them."""
    from chorus.training.presets import get_preset
    from chorus.transforms import MIN_SCALE

    floor = get_preset(task).data.min_spread
    suffix = f"-floor{floor:g}" if floor != MIN_SCALE else ""
    return f"steps{get_method(method).steps(s.budget)}-{demos_tag(s, task)}{suffix}"


#: Goes up whenever how a trained model is evaluated changes (serving, execution, scoring): cells and
#: videos carry it (``-eval<V>``), models do not, so a rerun re-evaluates cached models instead of mixing
#: results of two evaluations. 3: delta dims whose offsets never varied in a robot's data (the base of a
#: robot that never drives) come out as the data's offset, not the model's (``RobotPipeline.outputs``);
#: before, a model's error there added up into a drifting base. (2, superseded: every constant dim held.)
EVAL_VERSION = 3


def cell_tag(s: HarnessSettings, task: str, method: str) -> str:
    """``budget_tag`` plus the evaluation version, ``-open<F>`` when the grippers have a dead band and
    ``-noise<S>`` when the policies sample with a noise scale other than 1."""
    band = f"-open{s.gripper_open_below:g}" if s.gripper_open_below > 0 else ""
    noise = f"-noise{s.noise_scale:g}" if s.noise_scale != 1.0 else ""
    return budget_tag(s, task, method) + (f"-eval{EVAL_VERSION}" if EVAL_VERSION > 1 else "") + band + noise


def cell_path(s: HarnessSettings, task: str, method: str, seed: int, protocol: str) -> Path:
    return s.reports / "cache" / task / method / cell_tag(s, task, method) / f"seed{seed}" / f"{protocol}.json"


def video_path(s: HarnessSettings, task: str, method: str, protocol: str) -> Path:
    """The first rollout's video of a cell, keyed like the cell (budget, demonstrations, revision), so a
    report never links a video of another model."""
    return s.reports / "videos" / f"{task}_{method}_{cell_tag(s, task, method)}_{protocol}.mp4"


def read_cell(s: HarnessSettings, task: str, method: str, seed: int, protocol: str) -> dict[str, Any] | None:
    p = cell_path(s, task, method, seed, protocol)
    return json.loads(p.read_text()) if p.is_file() else None


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)  # a cell exists whole or not at all


# ------------------------------------------------------------------------------------------------ stages
def ensure_data(s: HarnessSettings, task: str) -> Path:
    import shutil

    from chorus.data.stats import NORM_STATS_NAME
    from chorus.sim.collect import collect_with_stats

    root = s.work / "data" / f"{task}-{demos_tag(s, task)}"
    if (root / NORM_STATS_NAME).is_file():
        return root
    if root.exists():  # an interrupted collection: start it again
        shutil.rmtree(root)
    n = s.demos or DEMOS[task]
    collect_with_stats(task, n, root, workers=s.workers, seed=0, short_streams=SHORT_STREAMS.get(task))
    return root


def ensure_models(s: HarnessSettings, task: str, method: str, seed: int) -> dict[str, Any]:
    """{robots: {robot: checkpoint}, train_s}: trained once, then read from ``models.json``."""
    out = s.work / "models" / task / method / budget_tag(s, task, method) / f"seed{seed}"
    done = out / "models.json"
    if done.is_file():
        return json.loads(done.read_text())
    data = ensure_data(s, task)
    t0 = time.perf_counter()
    robots = get_method(method).train(task, data, out, seed, s.budget)
    info = {"robots": robots, "train_s": time.perf_counter() - t0, "budget": asdict(s.budget), "demos": str(data)}
    _write_json(done, info)
    return info


def evaluate_cell(
    s: HarnessSettings, task: str, method: str, seed: int, protocol: Protocol, models: dict[str, Any]
) -> dict[str, Any]:
    from chorus.runtime.evaluate import EvalSettings, evaluate, serve_checkpoints

    video = video_path(s, task, method, protocol.name) if s.videos and seed == 0 else None
    t0 = time.perf_counter()
    robots = {r: c for r, c in models["robots"].items() if r not in protocol.scripted}
    central = get_method(method).centralized
    clean = protocol.episodes - protocol.distractor_episodes
    band = s.gripper_open_below
    runs = [
        EvalSettings(clean, EVAL_SEED, perturb=protocol.perturb, scripted=protocol.scripted, centralized=central,
                     gripper_open_below=band),
        EvalSettings(
            protocol.distractor_episodes, DISTRACTOR_SEED, distractors=True, perturb=protocol.perturb,
            scripted=protocol.scripted, centralized=central, gripper_open_below=band,
        ),
    ]  # fmt: skip
    episodes = []
    with serve_checkpoints(robots, noise_scale=s.noise_scale) as connect, progress() as bar:
        job = bar.add_task(f"{task} / {method} / seed {seed} / {protocol.name}", total=protocol.episodes)
        for i, es in enumerate(runs):
            if es.episodes == 0:
                continue
            reports = evaluate(
                task,
                connect,
                es,
                video=video if i == 0 else None,
                caption=get_method(method).label,
                on_episode=lambda _: bar.advance(job),
            )
            episodes += [{**asdict(r), "distractors": es.distractors} for r in reports]
    scores = [e["score"] for e in episodes]
    cell = {
        "task": task,
        "method": method,
        "seed": seed,
        "protocol": asdict(protocol),
        "scores": scores,
        "recovered": sum(1 for x in scores if x >= 1.0),
        "eval_s": time.perf_counter() - t0,
        "train_s": models.get("train_s"),
        "video": str(video) if video is not None and video.exists() else None,
        "episodes": episodes,
    }
    _write_json(cell_path(s, task, method, seed, protocol.name), cell)
    return cell


def run_experiment(name: str, s: HarnessSettings) -> Path:
    """Fill every missing cell of an experiment, then write its report. Returns the report's path."""
    from chorus.experiments.report import write_report

    if name == "table1":
        from chorus.experiments.table1 import write_table1

        return write_table1(s.reports / "table1")
    exp = get_experiment(name)
    for kind, chosen, have in (("task", s.tasks, exp.tasks), ("method", s.methods, exp.methods)):
        bad = sorted(set(chosen) - set(have))
        if bad:
            raise ChorusError(f"{name} has no {kind} {bad} (its {kind}s: {', '.join(have)})")
    t0 = time.perf_counter()
    for task in (t for t in exp.tasks if not s.tasks or t in s.tasks):
        for method in (m for m in exp.methods if exp.runs(task, m) and (not s.methods or m in s.methods)):
            for seed in range(s.seeds):
                protocols = exp.protocols(s.rollouts)
                missing = [p for p in protocols if read_cell(s, task, method, seed, p.name) is None]
                if not missing:
                    console.print(f"cached: {task} / {method} / seed {seed}")
                    continue
                models = ensure_models(s, task, method, seed)
                for p in missing:
                    cell = evaluate_cell(s, task, method, seed, p, models)
                    console.print(f"{task} / {method} / seed {seed} / {p.name}: scores {cell['scores']}")
    console.print(f"{name}: cells filled in {(time.perf_counter() - t0) / 60:.1f} min")
    return write_report(exp, s)
