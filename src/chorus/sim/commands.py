"""`chorus sim tasks | collect | play`: the simulated team from the command line."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from chorus.console import console, err_console, progress, table
from chorus.errors import ChorusError


def _hw(image_size: int) -> tuple[int, int]:
    if not 8 <= image_size <= 512:
        raise ChorusError(f"--image-size {image_size}: the renderer makes 8..512 px cameras")
    return (image_size, image_size)


@dataclass(frozen=True)
class SimTasks:
    """List the simulated team tasks: robots, rates, cameras."""

    def run(self) -> None:
        from chorus.sim.tasks import get_task, list_tasks

        t = table("simulated tasks", "task", "instruction", "robots (embodiment, Hz, cameras)", "horizon s")
        for name in list_tasks():
            task = get_task(name)
            robots = "; ".join(
                f"{p.name} ({p.spec.key}, {p.spec.control_hz:g} Hz, {'+'.join(p.spec.camera_names)})"
                for p in task.robots()
            )
            t.add_row(name, task.task_text, robots, f"{task.horizon_s:g}")
        console.print(t)


@dataclass(frozen=True)
class SimCollect:
    """Record scripted demonstrations of a task as a team dataset (only successful episodes are kept)."""

    task: tyro.conf.Positional[str]  # a name from `chorus sim tasks`
    episodes: int = 20  # successful demonstrations to keep
    out: Path = Path("outputs/sim")  # new team directory
    workers: int = 1  # simulation processes
    seed: int = 0  # first episode seed (episode i uses seed + i)
    image_size: int = 64  # camera resolution (square), px

    def run(self) -> None:
        from chorus.sim.collect import collect
        from chorus.sim.tasks import get_task

        hw = _hw(self.image_size)
        get_task(self.task)  # a bad name fails before the progress bar starts
        if self.episodes < 1:
            raise ChorusError("episodes must be at least 1")
        if self.out.exists() and any(self.out.iterdir()):
            raise ChorusError(f"{self.out}: directory exists and is not empty")
        t0 = time.perf_counter()
        with progress() as bar:
            job = bar.add_task(f"collecting {self.task}", total=self.episodes)

            def update(r) -> None:
                bar.update(job, completed=r.kept, description=f"collecting {self.task} ({r.attempts} tried)")

            report = collect(
                self.task, self.episodes, self.out, workers=self.workers, seed=self.seed, image_hw=hw, progress=update
            )
        wall = time.perf_counter() - t0
        console.print(
            f"ok: {report.kept} demonstrations of '{self.task}' in {self.out} — scripted success "
            f"{report.kept}/{report.attempts} ({100 * report.success_rate:.0f}%), {wall:.0f} s "
            f"({60 * report.attempts / wall:.1f} episodes/min, {report.sim_seconds / wall:.1f}x real time)"
        )
        vis = ", ".join(f"{n} {100 * v:.0f}%" for n, v in report.visibility.items())
        console.print(f"collection rule (teammates and workspace in view at checked ticks): {vis}")
        if report.failed_seeds:
            console.print(f"failed seeds (discarded): {report.failed_seeds}")


@dataclass(frozen=True)
class SimPlay:
    """Roll out a task and write a video: each robot's own views tiled beside a third-person view."""

    task: tyro.conf.Positional[str]
    policy: str = "scripted"  # who drives the robots (scripted operators; trained policies come with `chorus rollout`)
    video: Path = Path("outputs/sim/play.mp4")
    seed: int = 0
    image_size: int = 64
    distractors: bool = False  # evaluation clutter absent from demonstrations
    seconds: float | None = None  # stop early (default: the task's horizon)

    def run(self) -> None:
        from chorus.sim.play import play
        from chorus.sim.tasks import TaskConfig, get_task
        from chorus.sim.team import SimTeam

        if self.policy != "scripted":
            raise ChorusError(f"unknown policy '{self.policy}' (this command plays: scripted)")
        task = get_task(self.task, TaskConfig(_hw(self.image_size), self.distractors))
        self.video.parent.mkdir(parents=True, exist_ok=True)
        team = SimTeam(task, seed=self.seed)
        try:
            with progress() as bar:
                job = bar.add_task(f"playing {self.task}", total=self.seconds or task.horizon_s)
                score = play(team, self.video, progress=lambda t: bar.update(job, completed=t), seconds=self.seconds)
        finally:
            team.close()
        console.print(f"ok: {self.video} — score {score:g}")
        err_console.print("views: overview | per robot: top above wrist")


SimCommand = (
    Annotated[SimTasks, tyro.conf.subcommand("tasks")]
    | Annotated[SimCollect, tyro.conf.subcommand("collect")]
    | Annotated[SimPlay, tyro.conf.subcommand("play")]
)


@dataclass(frozen=True)
class Sim:
    """Simulated teams: tasks, collect, play."""

    cmd: SimCommand

    def run(self) -> None:
        self.cmd.run()
