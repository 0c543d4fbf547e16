"""Evaluate decentralized team policies in simulation: serve checkpoints, give every robot its own client,
run episodes, write a video of the first.

One entry point for `chorus rollout`, the demo and the experiment harness. A team is deployed from
one checkpoint for every robot (CHORUS) or one checkpoint per robot (a policy per robot, no weight
sharing); each distinct checkpoint gets its own server, and each robot connects to the one holding its
policy.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from chorus_client import PolicyClient

from chorus.runtime.rollout import EpisodeReport, LatencyModel, run_rollout

Connect = Callable[[str], PolicyClient]


@dataclass(frozen=True)
class EvalSettings:
    episodes: int = 10
    seed: int = 1000  # first episode seed (demonstrations use 0.., so these scenes are unseen)
    latency: LatencyModel = field(default_factory=LatencyModel)
    realtime: bool = False
    distractors: bool = False
    execution_s: float | None = None
    perturb: str | None = None
    blend_s: float = 0.0  # cross-fade of chunk boundaries (ChunkExecutor's blend), seconds
    gripper_open_below: float = 0.0  # gripper commands below this fraction of the range sent fully open; 0 = off
    scripted: tuple[str, ...] = ()  # robots driven by the task's scripted operator (perturbation protocol)
    centralized: bool = False  # one policy for the whole team, fed every robot's observation (a baseline)


def load_served_policy(
    path: str | Path, *, device: str = "cpu", noise_scale: float = 1.0
):  # -> Policy | DiffusionRobots
    """A CHORUS checkpoint (or run) as a :class:`chorus.policy.Policy`, a diffusion-policy checkpoint as
    :class:`chorus.baselines.diffusion.policy.DiffusionRobots`: both serve through the same server.
    ``noise_scale`` multiplies either sampler's starting noise (1: standard; 0: deterministic)."""
    from chorus.baselines.diffusion.train import is_diffusion_checkpoint

    if is_diffusion_checkpoint(path):
        from chorus.baselines.diffusion.policy import DiffusionRobots

        return DiffusionRobots.load(path, device=device, noise_scale=noise_scale)
    from chorus.policy import Policy

    return Policy.load(path, device=device, noise_scale=noise_scale)


@contextlib.contextmanager
def serve_checkpoints(
    checkpoints: str | Path | Mapping[str, str | Path],
    *,
    device: str = "cpu",
    api_key: str | None = None,
    noise_scale: float = 1.0,
) -> Iterator[Connect]:
    """Serve one checkpoint for the whole team, or ``{robot: checkpoint}``; yields ``connect(robot)``.
    Servers listen on 127.0.0.1 (free ports) and stop on exit; every policy samples with ``noise_scale``."""
    from chorus.serving.server import PolicyServer

    per_robot = dict(checkpoints) if isinstance(checkpoints, Mapping) else None
    paths = sorted({str(p) for p in per_robot.values()}) if per_robot else [str(checkpoints)]
    servers: dict[str, tuple[PolicyServer, int]] = {}
    try:
        for path in paths:
            server = PolicyServer(
                load_served_policy(path, device=device, noise_scale=noise_scale), port=0, api_key=api_key
            )
            servers[path] = (server, server.start_in_thread())

        def connect(robot: str) -> PolicyClient:
            path = str(per_robot[robot]) if per_robot and robot in per_robot else paths[0]
            return PolicyClient("127.0.0.1", servers[path][1], robot=robot, api_key=api_key)

        yield connect
    finally:
        for server, _ in servers.values():
            server.stop()


def evaluate(
    task: str,
    connect: Connect,
    settings: EvalSettings = EvalSettings(),
    *,
    video: Path | None = None,
    caption: str = "decentralized",
    on_episode: Callable[[EpisodeReport], None] | None = None,
) -> list[EpisodeReport]:
    """Run ``settings.episodes`` episodes (seeds ``seed``, ``seed + 1``, ...), decentralized unless
    ``settings.centralized``."""
    reports = []
    for i in range(settings.episodes):
        sink, close = video_sink(video, task, caption) if (video is not None and i == 0) else (None, None)
        try:
            rep = run_rollout(
                task,
                connect,
                seed=settings.seed + i,
                latency=settings.latency,
                realtime=settings.realtime,
                distractors=settings.distractors,
                execution_s=settings.execution_s,
                blend_s=settings.blend_s,
                gripper_open_below=settings.gripper_open_below,
                perturb=settings.perturb,
                scripted=settings.scripted,
                centralized=settings.centralized,
                frame_sink=sink,
            )
        finally:
            if close is not None:
                close()
        reports.append(rep)
        if on_episode is not None:
            on_episode(rep)
    return reports


def video_sink(path: Path, task: str, caption: str):
    """-> (frame_sink for ``run_rollout``, close): every robot's views tiled beside the overview, as mp4."""
    from chorus.data.video import PREVIEW, VideoEncoder
    from chorus.sim.play import compose

    state: dict = {"enc": None}

    def sink(team, views, t) -> None:
        frame = compose(team, views, f"{task} ({caption}) t={t:5.2f}s score {team.task.score():.1f}")
        if state["enc"] is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            fps = int(max(h.control_hz for h in team.handles.values()))
            state["enc"] = VideoEncoder(path, height=frame.shape[0], width=frame.shape[1], fps=fps, **PREVIEW)
        state["enc"].add(frame)

    def close() -> None:
        if state["enc"] is not None:
            state["enc"].close()

    return sink, close
