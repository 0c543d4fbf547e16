"""`chorus experiment q1|q2|q3|q4|async|table1|all|prune`: the paper's questions rerun in simulation under the
evaluation protocol, with one report per question (``chorus.eval``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

import tyro

from chorus.console import console
from chorus.errors import ChorusError
from chorus.eval.harness import HarnessSettings
from chorus.runtime.settings import EvalSettings


@dataclass(frozen=True)
class ExperimentCommand:
    """Train (or reuse cached) models per task, method and seed, evaluate every cell on paired scenes, and
    write reports/<question>/report.md (goals, intervals, paired tests, chart, ablations, videos) and
    reports/README.md. Interrupted runs resume. `prune` deletes cached cells no report uses."""

    name: tyro.conf.Positional[str]  # q1 | q2 | q3 | q4 | async | table1 | all | prune
    harness: Annotated[HarnessSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=HarnessSettings)
    #: the evaluation of every cell (the canonical one is the library's defaults; anything else makes
    #: cells of its own and is said in the reports)
    eval: EvalSettings = field(default_factory=EvalSettings)

    def run(self) -> None:
        from chorus.eval.harness import fill_cells, prune
        from chorus.eval.protocol import ALL, get_experiment
        from chorus.eval.report import write_index, write_report
        from chorus.eval.table1 import write_table1

        s = self.harness
        for k in ("seeds", "workers"):
            if getattr(s, k) < 1:
                raise ChorusError(f"--{k} must be at least 1")
        if s.budget.steps < 1 or s.budget.diffusion_steps < 1:
            raise ChorusError("--steps and --diffusion-steps must be at least 1")
        if self.name == "prune":
            gone = prune(s, self.eval)
            console.print(f"ok: {len(gone)} superseded cells removed from {s.reports / 'cache'}")
            return
        names = list(ALL) if self.name == "all" else [self.name]
        for n in names:
            if n != "table1":
                get_experiment(n)  # a typo fails before anything runs
        for n in names:
            if n == "table1":
                report = write_table1(s.reports / "table1")
            else:
                exp = get_experiment(n)
                fill_cells(exp, s, self.eval)
                report = write_report(exp, s, self.eval)
                write_index(s, self.eval)
            console.print(f"ok: {report}")
