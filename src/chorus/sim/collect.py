"""Scripted demonstrations recorded as a team dataset (one LeRobot v3 dataset per robot + team.json).

Each robot's stream holds what its own cameras and state showed at its own control ticks and the
command its operator sent. Only successful demonstrations are kept (as with human teleoperation); the
success rate and the collection rule (every robot keeps its teammates and the workspace in view) are
reported. Episodes are simulated in worker processes and written in seed order by this one.

``short_streams`` reproduces the paper's asymmetric three-robot data (App. B: part of the Kinova's
door-opening recordings were lost): in that fraction of kept episodes the named robot's stream stops
early (after 30-70 % of its frames, drawn per episode), while its teammates' streams are whole.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chorus.data.team import TeamWriter
from chorus.errors import ChorusError, require_new_dir
from chorus.sim.demonstrators import Demonstrators
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.team import EpisodeResult, Recording, SimTeam, run_episode, scripted_controllers

VISIBILITY_EVERY = 5  # check the collection rule on every 5th control tick of each robot
#: observation.environment_state's entries in collected teams: Task.look_target
LOOK_TARGET_NAMES = ("target_x", "target_y", "target_z")


@dataclass
class CollectReport:
    task: str
    out: Path
    kept: int = 0
    attempts: int = 0
    failed_seeds: list[int] = field(default_factory=list)
    visibility: dict[str, float] = field(default_factory=dict)  # mean over kept episodes, per robot
    sim_seconds: float = 0.0
    shortened: dict[str, list[int]] = field(default_factory=dict)  # robot -> kept episodes cut short

    @property
    def success_rate(self) -> float:
        return self.kept / self.attempts if self.attempts else 0.0


def simulate(
    task_name: str,
    seed: int,
    image_hw: tuple[int, int],
    distractors: bool = False,
    demonstrators: Demonstrators | None = None,
) -> EpisodeResult:
    """One scripted episode with recording (runs in a worker process)."""
    task = get_task(task_name, TaskConfig(image_hw, distractors))
    team = SimTeam(task, seed=seed)
    try:
        return run_episode(
            team,
            scripted_controllers(team, demonstrators),
            record=True,
            check_visibility_every=VISIBILITY_EVERY,
            stop_after_success_s=task.record_tail_s,
        )
    finally:
        team.close()


def _simulate_star(args: tuple[str, int, tuple[int, int], Demonstrators | None]) -> EpisodeResult:
    task, seed, hw, demonstrators = args
    return simulate(task, seed, hw, demonstrators=demonstrators)


def _results(
    task: str,
    seeds: Iterator[int],
    image_hw: tuple[int, int],
    workers: int,
    demonstrators: Demonstrators | None = None,
) -> Iterator[EpisodeResult]:
    jobs = ((task, s, image_hw, demonstrators) for s in seeds)
    if workers <= 1:
        yield from map(_simulate_star, jobs)
        return
    # spawn, not fork: an offscreen GL context must not be inherited by a child
    with mp.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap(_simulate_star, jobs)


def collect(
    task_name: str,
    episodes: int,
    out: str | Path,
    *,
    workers: int = 1,
    seed: int = 0,
    image_hw: tuple[int, int] = (64, 64),
    max_attempts: int | None = None,
    short_streams: Mapping[str, float] | None = None,
    demonstrators: Demonstrators | None = None,
    progress=None,
) -> CollectReport:
    """Record ``episodes`` successful scripted demonstrations of ``task_name`` into a new team dataset.

    ``short_streams`` = {robot: fraction}: in round(fraction x episodes) of the kept episodes (chosen from
    ``seed``), the robot's recording stops early, as when part of a robot's data is lost. ``demonstrators``:
    how the scripted operators vary beyond the protocol's (reach noise, wandering wrists, retries;
    :func:`chorus.sim.team.scripted_controllers`)."""
    if episodes < 1:
        raise ChorusError("episodes must be at least 1")
    task = get_task(task_name, TaskConfig(image_hw))
    if demonstrators is not None:
        demonstrators.check_for(task)  # before the directory is made
    short = check_short_streams(short_streams or {}, [p.name for p in task.robots()])
    out = Path(out)
    require_new_dir(out)
    placements = task.robots()
    roles = task.roles()
    writer = TeamWriter.create(
        out,
        team=task.name,
        task=task.task_text,
        robots=[(p.name, p.spec, roles[p.name]) for p in placements],
        env_state_names=list(LOOK_TARGET_NAMES),
    )
    report = CollectReport(task_name, out, shortened={r: [] for r in short})
    limit = max_attempts or max(episodes + 5, int(episodes * 1.5))
    vis_sum = {p.name: 0.0 for p in placements}
    results = _results(task_name, iter(range(seed, seed + limit)), image_hw, workers, demonstrators)
    try:
        _record(results, writer, report, vis_sum, episodes, progress, _Shortener(short, seed, episodes))
    finally:
        results.close()  # stops the worker pool once enough episodes are kept
    writer.finalize()
    report.visibility = {n: (v / report.kept if report.kept else float("nan")) for n, v in vis_sum.items()}
    if report.kept < episodes:
        raise ChorusError(
            f"only {report.kept} of {report.attempts} scripted episodes succeeded (seeds failed: "
            f"{report.failed_seeds[:10]}); {out} holds the {report.kept} kept"
        )
    return report


def check_short_streams(short: Mapping[str, float], robots: list[str]) -> dict[str, float]:
    unknown = sorted(set(short) - set(robots))
    if unknown:
        raise ChorusError(f"short streams for {unknown}: the team has {robots}")
    bad = {r: f for r, f in short.items() if not 0.0 <= f <= 1.0}
    if bad:
        raise ChorusError(f"short-stream fractions must lie in [0, 1], got {bad}")
    return dict(short)


class _Shortener:
    """Decides, per kept episode and robot, whether (and where) the robot's stream stops early: exactly
    round(fraction x episodes) of the kept episodes, chosen from ``seed``."""

    def __init__(self, short: dict[str, float], seed: int, episodes: int) -> None:
        self.rng = np.random.default_rng([seed, 7919])
        self.cut_episodes = {
            r: set(self.rng.permutation(episodes)[: round(f * episodes)].tolist()) for r, f in short.items()
        }

    def cut(self, robot: str, episode: int, rec: Recording) -> Recording:
        if episode not in self.cut_episodes.get(robot, ()):
            return rec
        n = max(1, int(len(rec.times) * self.rng.uniform(0.3, 0.7)))
        return rec.cut(n)


def _record(
    results,
    writer: TeamWriter,
    report: CollectReport,
    vis_sum: dict[str, float],
    episodes: int,
    progress,
    shortener: _Shortener,
) -> None:
    for res in results:
        report.attempts += 1
        report.sim_seconds += res.sim_seconds
        if res.score >= 1.0:
            ep = writer.start_episode()
            for name, rec in res.recordings.items():
                kept = shortener.cut(name, report.kept, rec)
                if len(kept.times) < len(rec.times):
                    report.shortened[name].append(report.kept)
                kept.write_to(ep[name])
            writer.save_episode(ep, start_time={n: rec.times[0] for n, rec in res.recordings.items()})
            report.kept += 1
            for n, v in res.visibility.items():
                vis_sum[n] += v
        else:
            report.failed_seeds.append(res.seed)
        if progress is not None:
            progress(report)
        if report.kept >= episodes:
            break


def collect_with_stats(
    task_name: str,
    episodes: int,
    out: str | Path,
    *,
    workers: int = 1,
    seed: int = 0,
    short_streams: Mapping[str, float] | None = None,
    demonstrators: Demonstrators | None = None,
) -> CollectReport:
    """``collect`` with a progress bar, then the team's per-robot norm stats (ready to train on)."""
    from chorus.console import progress
    from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
    from chorus.data.team import TeamDataset

    with progress() as bar:
        job = bar.add_task(f"collecting {task_name}", total=episodes)
        report = collect(
            task_name,
            episodes,
            out,
            workers=workers,
            seed=seed,
            short_streams=short_streams,
            demonstrators=demonstrators,
            progress=lambda r: bar.update(
                job, completed=r.kept, description=f"collecting {task_name} ({r.attempts} tried)"
            ),
        )
    save_stats(Path(out) / NORM_STATS_NAME, compute_team_stats(TeamDataset(out)))
    return report
