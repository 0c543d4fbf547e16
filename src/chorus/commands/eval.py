"""`chorus eval grasps | probe | gripper | teacher | sensitivity`: what a trained policy does with its hands,
what its plans depend on, what decides its gripper, whether it plans where its demonstrations went, and
which of its state dims its plan hangs on."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from chorus.console import console
from chorus.runtime.settings import EvalSettings
from chorus.sim.solo_scene import SoloScene


@dataclass(frozen=True)
class EvalGrasps:
    """Roll a policy out (the library's evaluation settings unless flags change them) and log, per robot,
    how often it got hold of its object and where its hand was against its grasp target when it first
    closed. The events and targets are the task's own (`Task.grasp_events`, `Task.grasp_target`)."""

    checkpoint: tyro.conf.Positional[str]  # a checkpoint/run directory, or a harness models.json
    task: tyro.conf.Positional[str]  # a name from `chorus sim tasks`
    settings: Annotated[EvalSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=EvalSettings)
    trace: bool = False  # also print the first episode every 0.5 s
    #: ROBOT EVENT: one of the task's cues (`chorus sim cues`); also count the robot's first closes that
    #: came before that event (e.g. handover: kinova book_presented)
    close_cue: tuple[str, str] | None = None
    out: Path | None = None  # also write every episode's first close and cue time here (JSON)
    #: ROBOT: a teammate to hold back by each of --hold-back-s (needs --close-cue): the same scenes once
    #: per delay, and how far the close-cue robot's first close moves with its cue (chorus.eval.holdback)
    hold_back: str | None = None
    hold_back_s: tuple[float, ...] = (0.0, 3.0, 6.0)  # the teammate's extra start delays, s

    def run(self) -> None:
        import json

        from chorus.eval.holdback import hold_back
        from chorus.eval.probes import grasps
        from chorus.sim.tasks import get_task

        get_task(self.task)  # a typo fails before anything loads
        report: Any
        if self.hold_back is not None:
            if self.trace:
                from chorus.errors import ChorusError

                raise ChorusError("--trace prints one episode of one rollout: run it without --hold-back")
            report = hold_back(
                self.checkpoint, self.task, self.settings, self.close_cue, self.hold_back, self.hold_back_s
            )
        else:
            report = grasps(self.checkpoint, self.task, self.settings, trace=self.trace, close_cue=self.close_cue)
        for line in report.lines():  # one line each, unwrapped: the counts are read and grepped by line
            console.print(line, markup=False, highlight=False, soft_wrap=True)
        if self.out is not None:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.out.write_text(json.dumps(report.to_json(), indent=1) + "\n")
            console.print(f"wrote {self.out}", markup=False, highlight=False)


@dataclass(frozen=True)
class EvalProbe:
    """What one robot's first plan depends on: over scenes' t = 0 observations, where its first chunk's
    last end-effector target lies, how far it moves with every camera blanked and with the state blanked
    (set to the middle of its training range), and how far it follows the robot's look target across the
    scenes (slope 1: as far as the target moves)."""

    checkpoint: tyro.conf.Positional[Path]  # a CHORUS checkpoint or run directory
    #: a name from `chorus sim tasks`, or a pretraining skill (reach, pick_place, push, drawer) for a
    #: single-robot policy such as the tiny base
    task: tyro.conf.Positional[str]
    robot: tyro.conf.Positional[str]  # one of the task's robots (a pretraining skill's: kinova, arx, yam)
    scenes: int = 6  # scenes from --seed
    seed: int = 1000
    draws: int = 8  # noise draws per observation (the same draws for every scene and blanking)
    noise_scale: float = 1.0  # the sampler's noise scale (1: π0.5's sampling, so draws differ)
    device: str = "cpu"
    #: a pretraining skill's scenes (as its corpus was collected: `scene` in its corpus.json)
    scene: SoloScene = field(default_factory=SoloScene)

    def run(self) -> None:
        from chorus.errors import ChorusError
        from chorus.eval.probes import probe, probe_task
        from chorus.policy import Policy, check_noise_scale

        probe_task(self.task, self.robot, scene=self.scene)
        check_noise_scale(self.noise_scale)
        if self.scenes < 1 or self.draws < 1:
            raise ChorusError(f"--scenes and --draws must be >= 1 (got {self.scenes}, {self.draws})")
        policy = Policy.load(self.checkpoint, device=self.device, noise_scale=self.noise_scale)
        report = probe(
            policy, self.task, self.robot, scenes=self.scenes, seed=self.seed, draws=self.draws, scene=self.scene
        )
        for line in report.lines():
            console.print(line, markup=False, highlight=False)


@dataclass(frozen=True)
class EvalGripper:
    """What decides one robot's gripper: roll the policy out, record every query the robot makes, and ask
    each again with one thing changed (each state group set to its training mean, every camera blanked).
    Per side of the gripper (closed, open), how many of the decisions to move it to the other side within
    the executed part of a chunk each change stops, and how many it starts (chorus.eval.gripper)."""

    checkpoint: tyro.conf.Positional[str]  # a checkpoint/run directory, or a harness models.json
    task: tyro.conf.Positional[str]  # a name from `chorus sim tasks`
    robot: tyro.conf.Positional[str]  # one of the task's robots, driven by the policy
    settings: Annotated[EvalSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=EvalSettings)
    #: a gripper reading (0 open .. 1 closed) at or above this counts as closed; it belongs in the gap
    #: between the robot's open and holding readings, which the report's reading counts show (the YAM
    #: holds a tape case or a book at 0.4-0.55, basket_lift's half-open approach reads 0.3-0.4)
    closed_above: float = 0.5
    out: Path | None = None  # also write the counts as JSON

    def run(self) -> None:
        from chorus.console import progress
        from chorus.eval.gripper import gripper_probe, write_json
        from chorus.sim.tasks import get_task

        get_task(self.task)
        with progress() as bar:
            jobs: dict[str, int] = {}

            def tell(stage: str, done: int, total: int) -> None:
                if stage not in jobs:
                    jobs[stage] = bar.add_task(f"{self.robot}: {stage}", total=total)
                bar.update(jobs[stage], completed=done)

            report = gripper_probe(
                self.checkpoint, self.task, self.robot, self.settings, closed_above=self.closed_above, progress=tell
            )
        for line in report.lines():
            console.print(line, markup=False, highlight=False)
        if self.out is not None:
            write_json(report, self.out)


def _on_demonstrations(
    checkpoint: str, robot: str, device: str, probe: Callable[[Any, Callable[[int, int], None]], Any]
) -> Any:
    """Load the policy serving ``robot`` (a checkpoint or a harness models.json), run ``probe(policy,
    progress)`` over its demonstrations under a progress bar, print the report's lines; the report."""
    from chorus.console import progress
    from chorus.eval.probes import checkpoints_of
    from chorus.policy import Policy

    ckpts = checkpoints_of(checkpoint, [robot])
    path = ckpts.get(robot, ckpts.get("team")) if isinstance(ckpts, dict) else ckpts
    policy = Policy.load(path, device=device)
    with progress() as bar:
        job = bar.add_task(f"{robot}: demonstrations", total=None)

        def tell(done: int, total: int) -> None:
            bar.update(job, completed=done, total=total)

        report = probe(policy, tell)
    for line in report.lines():
        console.print(line, markup=False, highlight=False)
    return report


@dataclass(frozen=True)
class EvalTeacher:
    """Teacher-forced: on each demonstration's own observations a few ticks before its gripper closes,
    where does the policy plan its hand at that close, against where the demonstration went — across
    episodes, per axis (gain, correlation, error), with the cameras and with every camera blanked
    (chorus.eval.teacher). Tells an underfit from a closed-loop failure."""

    checkpoint: tyro.conf.Positional[str]  # a checkpoint/run directory, or a harness models.json
    data: tyro.conf.Positional[Path]  # a team dataset with the robot's demonstrations (e.g. the training data)
    robot: tyro.conf.Positional[str]  # one of the dataset's robots, served by the policy
    before: tuple[int, ...] = (6, 18, 30, 45)  # ticks of the robot ahead of the demonstrated close
    closed_above: float = 0.5  # a demonstrated gripper command at or above this is a close
    device: str = "cpu"
    out: Path | None = None  # also write the fits as JSON

    def run(self) -> None:
        from chorus.eval.teacher import teacher_probe, write_json

        report = _on_demonstrations(
            self.checkpoint,
            self.robot,
            self.device,
            lambda policy, tell: teacher_probe(
                policy, self.data, self.robot, before=self.before, closed_above=self.closed_above, progress=tell
            ),
        )
        if self.out is not None:
            write_json(report, self.out)


@dataclass(frozen=True)
class EvalSensitivity:
    """State sensitivity: on a robot's own demonstrated ticks, each state dim moved by a few of the prompt's
    256 state bins, against blanking every camera: how far each moves the plan, per action group
    (chorus.eval.sensitivity). A dim one bin of which moves the plan as far as the cameras is a shortcut."""

    checkpoint: tyro.conf.Positional[str]  # a checkpoint/run directory, or a harness models.json
    data: tyro.conf.Positional[Path]  # a team dataset with the robot's demonstrations (e.g. the training data)
    robot: tyro.conf.Positional[str]  # one of the dataset's robots, served by the policy
    bins: tuple[int, ...] = (1, 6)  # shifts, in state bins (each applied up and down)
    ticks: int = 4  # ticks per demonstration, evenly spread over it
    seed: int = 0  # the noise every plan of a tick starts from (unused at the default noise scale 0)
    device: str = "cpu"
    out: Path | None = None  # also write the table as JSON

    def run(self) -> None:
        from chorus.eval.sensitivity import state_sensitivity, write_json

        report = _on_demonstrations(
            self.checkpoint,
            self.robot,
            self.device,
            lambda policy, tell: state_sensitivity(
                policy, self.data, self.robot, bins=self.bins, ticks=self.ticks, seed=self.seed, progress=tell
            ),
        )
        if self.out is not None:
            write_json(report, self.out)


EvalCommand = (
    Annotated[EvalGrasps, tyro.conf.subcommand("grasps")]
    | Annotated[EvalProbe, tyro.conf.subcommand("probe")]
    | Annotated[EvalGripper, tyro.conf.subcommand("gripper")]
    | Annotated[EvalTeacher, tyro.conf.subcommand("teacher")]
    | Annotated[EvalSensitivity, tyro.conf.subcommand("sensitivity")]
)


@dataclass(frozen=True)
class Eval:
    """Probes of trained policies: grasps, probe, gripper, teacher, sensitivity."""

    cmd: EvalCommand

    def run(self) -> None:
        self.cmd.run()
