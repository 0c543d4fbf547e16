"""`chorus rollout CHECKPOINT TASK`: rollouts of a trained policy in simulation through a policy server."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from chorus.console import console, err_console, progress, table
from chorus.errors import ChorusError
from chorus.runtime.settings import EvalSettings


@dataclass(frozen=True)
class Rollout:
    """Roll a trained team policy out in simulation: every robot its own client, executor and clock (a
    centralized baseline's checkpoint: one client for the team). The evaluation is the library's
    defaults, as the reports measure it, unless flags change it."""

    checkpoint: tyro.conf.Positional[Path]  # a checkpoint or run directory (CHORUS, or a baseline's)
    task: tyro.conf.Positional[str]  # a name from `chorus sim tasks`
    settings: Annotated[EvalSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=EvalSettings)
    server: str | None = None  # HOST:PORT of a running `chorus serve`; default: serve in this process
    api_key: str | None = None  # the --server's key; default $CHORUS_API_KEY (a flag shows in `ps`)
    video: Path | None = None  # mp4 of the first episode (every robot's views tiled)
    out: Path | None = None  # results JSON; default <checkpoint>/rollouts/<task>.json
    device: str = "cpu"

    def run(self) -> None:
        from chorus_client import PolicyClient

        from chorus.checkpoint import resolve_checkpoint
        from chorus.eval.methods import method_of_checkpoint
        from chorus.runtime.evaluate import evaluate, serve_checkpoints
        from chorus.runtime.rollout import mean_ci, write_results
        from chorus.sim.tasks import get_task

        get_task(self.task)  # a typo fails before anything loads
        s = self.settings
        method = method_of_checkpoint(self.checkpoint)
        with contextlib.ExitStack() as stack:
            if self.server is None:

                def load(path: str):
                    return method.load(path, device=self.device, noise_scale=s.noise_scale)

                connect = stack.enter_context(serve_checkpoints(self.checkpoint, load))
            else:
                if s.noise_scale != EvalSettings.noise_scale:
                    raise ChorusError("--noise-scale applies to a policy served here; pass it to `chorus serve`")
                host, _, p = self.server.rpartition(":")
                host = host or "127.0.0.1"
                key = self.api_key or os.environ.get("CHORUS_API_KEY") or None

                def connect(robot: str) -> PolicyClient:
                    return PolicyClient(host, int(p), robot=robot, api_key=key)

            bar = stack.enter_context(progress())
            job = bar.add_task(f"rollouts {self.task}", total=s.episodes)
            reports = evaluate(self.task, connect, s, deployment=method.deployment, video=self.video,
                               caption=method.deployment.name, on_episode=lambda _: bar.advance(job))  # fmt: skip
        t = table(
            f"{method.deployment.name} rollouts: {self.task} ({method.label})",
            "seed",
            "distractors",
            "score",
            "outcome",
            "controllers: requests / held ticks / latency (ticks)",
        )
        for r in reports:
            outcome = " ".join(f"{k}={int(v)}" for k, v in r.outcome.items())
            robots = "; ".join(
                f"{n} {st['requests']}/{st['held_ticks']}/{st['median_latency_ticks']:.0f}"
                for n, st in r.robots.items()
            )
            t.add_row(str(r.seed), "yes" if r.distractors else "", f"{r.score:.1f}", outcome, robots)
        console.print(t)
        for r in reports:
            for n, st in r.robots.items():
                if st["errors"]:
                    err_console.print(
                        f"note: seed {r.seed}, {n}: {st['errors']} failed queries, first: {st['first_error']}"
                    )
        from chorus.eval.stats import wilson

        mean, ci = mean_ci([r.score for r in reports])
        k = sum(1 for r in reports if r.score >= 1.0)
        lo, hi = wilson(k, len(reports))
        console.print(
            f"success {k}/{len(reports)} ({k / len(reports):.2f}, Wilson 95 % [{lo:.2f}, {hi:.2f}]); "
            f"mean half-credit score {mean:.2f} ± {ci:.2f}"
        )
        out = self.out or resolve_checkpoint(self.checkpoint) / "rollouts" / f"{self.task}.json"
        from chorus.runtime.settings import settings_key

        meta = {"task": self.task, "checkpoint": str(resolve_checkpoint(self.checkpoint)), "method": method.name,
                "settings": settings_key(s)}  # fmt: skip
        write_results(out, meta, reports)
        err_console.print(f"results: {out}" + (f"; video: {self.video}" if self.video else ""))
