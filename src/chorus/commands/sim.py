"""`chorus sim tasks | collect | play | perturb | collect-pretrain`: the simulator from the command line."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from chorus.console import console, err_console, progress, table
from chorus.errors import ChorusError, require_new_dir
from chorus.sim.demonstrators import Demonstrators
from chorus.sim.solo_scene import SoloScene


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
    #: ROBOT=FRACTION: in that fraction of episodes the robot's stream stops early (the paper's
    #: three-robot data: ``--short-streams kinova=0.47`` leaves the Kinova 18 whole streams of 34)
    short_streams: tuple[str, ...] = ()
    #: how the operators vary beyond the protocol's demonstrations (docs/sim.md)
    demonstrators: Annotated[Demonstrators, tyro.conf.OmitArgPrefixes] = field(default_factory=Demonstrators)

    def run(self) -> None:
        from chorus.sim.collect import check_short_streams, collect
        from chorus.sim.tasks import get_task

        hw = _hw(self.image_size)
        task = get_task(self.task)  # a bad name fails before the progress bar starts
        self.demonstrators.check_for(task)
        short = check_short_streams(_parse_fractions(self.short_streams), [p.name for p in task.robots()])
        if self.episodes < 1:
            raise ChorusError("episodes must be at least 1")
        require_new_dir(self.out)
        t0 = time.perf_counter()
        with progress() as bar:
            job = bar.add_task(f"collecting {self.task}", total=self.episodes)

            def update(r) -> None:
                bar.update(job, completed=r.kept, description=f"collecting {self.task} ({r.attempts} tried)")

            report = collect(
                self.task,
                self.episodes,
                self.out,
                workers=self.workers,
                seed=self.seed,
                image_hw=hw,
                short_streams=short,
                demonstrators=self.demonstrators,
                progress=update,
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
        for robot, eps in report.shortened.items():
            console.print(f"{robot}: stream cut short in {len(eps)} of {report.kept} episodes {eps}")


def _parse_fractions(items: tuple[str, ...]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise ChorusError(f"'{item}' is not ROBOT=FRACTION (e.g. kinova=0.47)")
    return out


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
    perturb: str | None = None  # a teammate perturbation the task offers ("left" / "right" for handover)

    def run(self) -> None:
        from chorus.sim.play import play
        from chorus.sim.tasks import TaskConfig, get_task
        from chorus.sim.team import SimTeam

        if self.policy != "scripted":
            raise ChorusError(f"unknown policy '{self.policy}' (this command plays: scripted)")
        task = get_task(self.task, TaskConfig(_hw(self.image_size), self.distractors, self.perturb))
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


@dataclass(frozen=True)
class SimPerturb:
    """Teammate perturbation (paper Q2): the scripted YAM shifts the presented book left or right while
    the Kinova reaches; count how often the Kinova still completes the handover."""

    task: tyro.conf.Positional[str]  # a task with perturbations (handover)
    side: Literal["left", "right", "both"] = "both"  # the YAM's own left (-x) or right (+x)
    trials: int = 10  # per side (the paper: 10 + 10)
    policy: str = "scripted"  # the Kinova's driver (scripted: the sanity check; trained policies: `chorus rollout`)
    seed: int = 0
    image_size: int = 64
    out: Path | None = None  # write the per-trial results as JSON

    def run(self) -> None:
        import json

        from chorus.sim.tasks import TaskConfig, get_task
        from chorus.sim.team import SimTeam, run_episode, scripted_controllers

        if self.policy != "scripted":
            raise ChorusError(f"unknown policy '{self.policy}' (this command runs: scripted)")
        if self.trials < 1:
            raise ChorusError("trials must be at least 1")
        sides = ["left", "right"] if self.side == "both" else [self.side]
        hw = _hw(self.image_size)
        for side in sides:
            get_task(self.task, TaskConfig(hw, perturb=side))  # fails fast on a task without perturbations
        results: dict[str, list[dict]] = {}
        with progress() as bar:
            job = bar.add_task(f"perturbing {self.task}", total=len(sides) * self.trials)
            for side in sides:
                rows = results.setdefault(side, [])
                for k in range(self.trials):
                    team = SimTeam(get_task(self.task, TaskConfig(hw, perturb=side)), seed=self.seed + k)
                    try:
                        res = run_episode(team, scripted_controllers(team))
                    finally:
                        team.close()
                    rows.append({"seed": self.seed + k, "score": res.score, "outcome": res.outcome})
                    bar.advance(job)
        t = table(
            f"{self.task}: teammate perturbation, policy {self.policy}", "side", "trials", "recovered", "mean score"
        )
        for side, rows in results.items():
            n_ok = sum(r["score"] >= 1.0 for r in rows)
            t.add_row(side, str(len(rows)), f"{n_ok}/{len(rows)}", f"{sum(r['score'] for r in rows) / len(rows):.2f}")
        console.print(t)
        if self.out is not None:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.out.write_text(json.dumps({"task": self.task, "policy": self.policy, "results": results}, indent=2))
            console.print(f"wrote {self.out}")


@dataclass(frozen=True)
class SimCollectPretrain:
    """Record the single-robot pretraining corpus: reach, pick-place, push, drawer for every embodiment,
    one LeRobot v3 dataset per embodiment (the stand-in for π0.5's pretraining data)."""

    episodes_per_task: int = 10  # successful episodes per (embodiment, task)
    out: Path = Path("outputs/pretrain")
    embodiments: tuple[str, ...] = ("kinova", "arx", "yam")
    tasks: tuple[str, ...] = ("reach", "pick_place", "push", "drawer")
    seed: int = 0
    image_size: int = 64
    scene: SoloScene = field(default_factory=SoloScene)  # larger objects to find, other-coloured distractors

    def run(self) -> None:
        from chorus.sim.pretrain import SoloTask, collect_pretrain

        hw = _hw(self.image_size)
        for e in self.embodiments:  # bad names fail before the progress bar starts
            for f in self.tasks:
                SoloTask(e, f)
        if self.episodes_per_task < 1:
            raise ChorusError("episodes-per-task must be at least 1")
        require_new_dir(self.out)
        total = len(self.embodiments) * len(self.tasks) * self.episodes_per_task
        done = {"n": 0}
        with progress() as bar:
            job = bar.add_task("pretraining corpus", total=total)

            def update(e: str, f: str, kept: int, tried: int) -> None:
                bar.update(job, description=f"pretraining corpus: {e} {f} ({kept}/{tried})")
                if kept > done.get((e, f), 0):
                    done[(e, f)] = kept
                    bar.advance(job)

            counts = collect_pretrain(
                self.out,
                episodes_per_task=self.episodes_per_task,
                embodiments=self.embodiments,
                families=self.tasks,
                seed=self.seed,
                image_hw=hw,
                scene=self.scene,
                progress=update,
            )
        t = table(f"pretraining corpus -> {self.out}", "embodiment", *self.tasks)
        for e, c in counts.items():
            t.add_row(e, *(f"{c[f]}/{c[f + '_tried']}" for f in self.tasks))
        console.print(t)
        console.print("kept/tried scripted episodes; one LeRobot v3 dataset per embodiment")


@dataclass(frozen=True)
class SimCues:
    """Cue audit: what each waiting robot's own cameras show of the event it waits for, at the policy's
    image and patch size (`chorus.sim.cues`): pixels and patches of the cue's bodies that change over the
    last second before the event, the robot's own motion excluded. Writes a picture per cue."""

    task: tyro.conf.Positional[str]
    episodes: int = 3  # scripted episodes from --seed
    seed: int = 0
    config: str = "pi05_tiny"  # the model whose image size and patch size the views are cut to
    lead_s: float = 1.0  # compare with the cue's bodies this long before the event
    out: Path = Path("outputs/cues")  # pictures (<task>_<robot>_<event>.png) and cues.json

    def run(self) -> None:
        import json

        from chorus.models.config import get_model_config
        from chorus.sim.cues import MIN_PATCHES, audit, picture, summarize
        from chorus.sim.tasks import get_task

        get_task(self.task)
        if self.episodes < 1 or not self.lead_s > 0:
            raise ChorusError("--episodes must be at least 1 and --lead-s > 0")
        v = get_model_config(self.config).vision
        with progress() as bar:
            job = bar.add_task(f"cues of {self.task}", total=None)
            results = audit(self.task, episodes=self.episodes, seed=self.seed, image_size=v.image_size,
                            patch=v.patch_size, lead_s=self.lead_s)  # fmt: skip
            bar.update(job, total=1, completed=1)
        rows = summarize(results)
        t = table(
            f"{self.task}: cues at {v.image_size} px, {v.patch_size} px patches (pass: >= {MIN_PATCHES} patches)",
            "cue", "camera", "changed px (median, min-max)", "changed patches", "passed",
        )  # fmt: skip
        for row in rows:
            first = True
            for cam, d in row["cameras"].items() or {"-": None}.items():
                px = "-" if d is None else f"{d['pixels']['median']:.0f} ({d['pixels']['min']}-{d['pixels']['max']})"
                pa = "-" if d is None else f"{d['patches']['median']:.0f} ({d['patches']['min']}-{d['patches']['max']})"
                passed = f"{row['passed']}/{row['episodes']}" if first else ""
                t.add_row(row["cue"] if first else "", cam, px, pa, passed)
                first = False
        console.print(t)
        self.out.mkdir(parents=True, exist_ok=True)
        for r in results:
            if r.seed == self.seed and r.t is not None:
                picture(r, self.out / f"{self.task}_{r.cue.robot}_{r.cue.event}.png")
        never = [row["cue"] for row in rows if row["happened"] < row["episodes"]]
        if never:
            console.print(f"note: in some episodes the event never happened: {', '.join(never)}")
        path = self.out / f"{self.task}_cues.json"
        path.write_text(json.dumps({"task": self.task, "config": self.config, "cues": rows}, indent=2) + "\n")
        console.print(f"wrote {path} and a picture per cue in {self.out}")


SimCommand = (
    Annotated[SimTasks, tyro.conf.subcommand("tasks")]
    | Annotated[SimCollect, tyro.conf.subcommand("collect")]
    | Annotated[SimPlay, tyro.conf.subcommand("play")]
    | Annotated[SimPerturb, tyro.conf.subcommand("perturb")]
    | Annotated[SimCollectPretrain, tyro.conf.subcommand("collect-pretrain")]
    | Annotated[SimCues, tyro.conf.subcommand("cues")]
)


@dataclass(frozen=True)
class Sim:
    """Simulated teams: tasks, collect, play, perturb, collect-pretrain."""

    cmd: SimCommand

    def run(self) -> None:
        self.cmd.run()
