"""`chorus experiment q1|q2|q3|q4|table1|all`: the paper's questions rerun in simulation, with reports."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from chorus.console import console
from chorus.errors import ChorusError
from chorus.experiments.methods import Budget

_BUDGET = Budget()  # one set of defaults for the command and the harness


@dataclass(frozen=True)
class ExperimentCommand:
    """Train (or reuse cached) models per task, method and seed, evaluate decentralized rollouts, and write
    reports/<experiment>/report.md with tables, a bar chart and rollout videos. Interrupted runs resume."""

    name: tyro.conf.Positional[str]  # q1 | q2 | q3 | q4 | table1 | all
    seeds: int = 1  # training seeds per (task, method)
    rollouts: int = 10  # per task (a third with distractors), or per side under perturbation
    steps: int = _BUDGET.steps  # LoRA finetuning steps per policy
    diffusion_steps: int = _BUDGET.diffusion_steps  # diffusion-policy steps per robot (from scratch)
    demos: int | None = None  # demonstrations per task (default: 60; the three-robot task 34, as the paper)
    reports: Path = Path("reports")
    work: Path = Path("outputs/experiments")  # demonstrations and models (large, not committed)
    workers: int = 2
    tasks: tuple[str, ...] = ()  # run only these of the experiment's tasks (default: all)
    methods: tuple[str, ...] = ()  # run only these of its methods (default: all); the report lists every cell
    #: evaluate with every robot's gripper dead band (commands below this fraction of the range sent fully
    #: open; 0 = off): cells of their own (``-open<F>``), models shared with the runs without
    gripper_open_below: float = 0.0
    #: multiply every policy's sampling noise by this (1: π0.5's sampling; 0: deterministic chunks): cells of
    #: their own (``-noise<S>``), models shared with the other runs
    noise_scale: float = 1.0

    def run(self) -> None:
        from chorus.experiments.harness import ALL, HarnessSettings, get_experiment, run_experiment

        names = list(ALL) if self.name == "all" else [self.name]
        for n in names:
            if n != "table1":
                get_experiment(n)  # a typo fails before anything runs
        for k in ("seeds", "rollouts", "steps", "diffusion_steps", "workers"):
            if getattr(self, k) < 1:
                raise ChorusError(f"--{k} must be at least 1")
        if not 0.0 <= self.gripper_open_below < 1.0:
            raise ChorusError(f"--gripper-open-below is a fraction in [0, 1), got {self.gripper_open_below}")
        from chorus.policy import check_noise_scale

        check_noise_scale(self.noise_scale)
        s = HarnessSettings(
            self.reports,
            self.work,
            self.seeds,
            self.rollouts,
            Budget(steps=self.steps, diffusion_steps=self.diffusion_steps),
            self.demos,
            self.workers,
            tasks=self.tasks,
            methods=self.methods,
            gripper_open_below=self.gripper_open_below,
            noise_scale=self.noise_scale,
        )
        for n in names:
            report = run_experiment(n, s)
            console.print(f"ok: {report}")
