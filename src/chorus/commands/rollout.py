"""``chorus rollout CHECKPOINT TASK --episodes N``: decentralized rollouts through a policy server."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

import tyro

from chorus.console import console, err_console, progress, table
from chorus.errors import ChorusError


def parse_latency(items: tuple[str, ...]) -> dict[str, float]:
    out = {}
    for it in items:
        name, _, ms = it.partition("=")
        try:
            out[name] = float(ms)
        except ValueError:
            raise ChorusError(f"--latency-ms takes ROBOT=MS items, got {it!r}") from None
        if not name or out[name] < 0:
            raise ChorusError(f"--latency-ms takes ROBOT=MS with MS >= 0, got {it!r}")
    return out


@dataclass(frozen=True)
class Rollout:
    """Roll a trained team policy out in simulation, decentralized: every robot its own client, executor and clock."""

    checkpoint: tyro.conf.Positional[Path]  # a checkpoint or run directory
    task: tyro.conf.Positional[str]  # a name from `chorus sim tasks`
    episodes: int = 10
    seed: int = 1000  # first episode seed (demonstrations use 0.., so these scenes are unseen)
    latency_ms: tuple[str, ...] = ()  # injected network round trip per robot, e.g. kinova=80 yam=20
    inference_ms: float = 50.0  # modelled server time per query, in simulated time
    jitter_ms: float = 0.0  # uniform +- jitter on every query's latency
    realtime: bool = False  # against the wall clock (latencies are then the real ones)
    distractors: bool = False  # evaluation clutter absent from the demonstrations
    execution_s: float | None = None  # seconds of each chunk executed; default: the task's (paper App. B)
    blend_s: float = 0.0  # cross-fade each new chunk into the old one's plan over this many seconds
    #: gripper dead band: commands below this fraction of the gripper's range are sent fully open (0 = off;
    #: 0.5 cures the YAM's early close on tape_measure, docs/experiments.md)
    gripper_open_below: float = 0.0
    #: multiply the sampler's starting noise by this (1: π0.5's sampling; 0: deterministic chunks); for a
    #: policy served here (a running `--server` has its own)
    noise_scale: float = 1.0
    server: str | None = None  # HOST:PORT of a running `chorus serve`; default: serve in this process
    api_key: str | None = None  # the --server's key; default $CHORUS_API_KEY (a flag shows in `ps`)
    video: Path | None = None  # mp4 of the first episode (every robot's views tiled)
    out: Path | None = None  # results JSON; default <checkpoint>/rollouts/<task>.json
    device: str = "cpu"
    centralized: bool = False  # the checkpoint is a centralized baseline: one client gathers the whole team

    def run(self) -> None:
        from chorus_client import PolicyClient

        from chorus.runtime.evaluate import EvalSettings, evaluate, serve_checkpoints
        from chorus.runtime.rollout import LatencyModel, mean_ci, write_results
        from chorus.sim.tasks import get_task
        from chorus.training.checkpoints import resolve_checkpoint

        get_task(self.task)  # a typo fails before anything loads
        if self.episodes < 1:
            raise ChorusError("--episodes must be at least 1")
        if self.blend_s < 0:
            raise ChorusError(f"--blend-s must be >= 0 seconds, got {self.blend_s}")
        if not 0.0 <= self.gripper_open_below < 1.0:
            raise ChorusError(f"--gripper-open-below is a fraction in [0, 1), got {self.gripper_open_below}")
        if self.server is not None and self.noise_scale != 1.0:
            raise ChorusError("--noise-scale applies to a policy served here; pass it to `chorus serve` instead")
        if self.execution_s is not None and self.execution_s <= 0:
            raise ChorusError(f"--execution-s must be > 0 seconds, got {self.execution_s}")
        latency = LatencyModel(self.inference_ms, parse_latency(self.latency_ms), self.jitter_ms)
        settings = EvalSettings(
            self.episodes,
            self.seed,
            latency,
            self.realtime,
            self.distractors,
            self.execution_s,
            centralized=self.centralized,
            blend_s=self.blend_s,
            gripper_open_below=self.gripper_open_below,
        )
        with contextlib.ExitStack() as stack:
            if self.server is None:
                served = serve_checkpoints(self.checkpoint, device=self.device, noise_scale=self.noise_scale)
                connect = stack.enter_context(served)
            else:
                host, _, p = self.server.rpartition(":")
                host = host or "127.0.0.1"

                key = self.api_key or os.environ.get("CHORUS_API_KEY") or None

                def connect(robot: str) -> PolicyClient:
                    return PolicyClient(host, int(p), robot=robot, api_key=key)

            bar = stack.enter_context(progress())
            job = bar.add_task(f"rollouts {self.task}", total=self.episodes)
            reports = evaluate(self.task, connect, settings, video=self.video, on_episode=lambda _: bar.advance(job))
        t = table(
            f"{'centralized' if self.centralized else 'decentralized'} rollouts: {self.task}",
            "seed",
            "score",
            "outcome",
            "robots: requests / held ticks / latency (ticks)",
        )
        for r in reports:
            outcome = " ".join(f"{k}={int(v)}" for k, v in r.outcome.items())
            robots = "; ".join(
                f"{n} {s['requests']}/{s['held_ticks']}/{s['median_latency_ticks']:.0f}" for n, s in r.robots.items()
            )
            t.add_row(str(r.seed), f"{r.score:.1f}", outcome, robots)
        console.print(t)
        for r in reports:
            for n, s in r.robots.items():
                if s["errors"]:
                    err_console.print(
                        f"note: seed {r.seed}, {n}: {s['errors']} failed queries, first: {s['first_error']}"
                    )
        mean, ci = mean_ci([r.score for r in reports])
        console.print(f"mean score {mean:.2f} ± {ci:.2f} (95%) over {len(reports)} episodes")
        out = self.out or resolve_checkpoint(self.checkpoint) / "rollouts" / f"{self.task}.json"
        meta = {"task": self.task, "checkpoint": str(resolve_checkpoint(self.checkpoint)), "latency": vars(latency),
                "realtime": self.realtime, "distractors": self.distractors}  # fmt: skip
        write_results(out, meta, reports)
        err_console.print(f"results: {out}" + (f"; video: {self.video}" if self.video else ""))
