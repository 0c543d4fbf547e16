"""Evaluate team policies in simulation: serve them, connect every controller, run the settings' scenes,
write a video of the first.

One entry point for `chorus rollout`, the demo and the experiment harness. A team is served from one
policy for every robot (CHORUS) or one per robot (a policy per robot, no weight sharing): each distinct
checkpoint gets its own server, and each controller connects to the one holding its policy. How a
checkpoint becomes a served policy is the method's business (``load``); this module only serves it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from chorus_client import PolicyClient

from chorus import compute
from chorus.runtime.deployment import DECENTRALIZED, Deployment
from chorus.runtime.rollout import EpisodeReport, run_rollout
from chorus.runtime.settings import EvalSettings
from chorus.serving.protocol import ServedPolicy

Connect = Callable[[str], PolicyClient]
Loader = Callable[[str], ServedPolicy]  # a checkpoint's path -> the policy to serve


@contextlib.contextmanager
def serve_checkpoints(
    checkpoints: str | Path | Mapping[str, str | Path], load: Loader, *, api_key: str | None = None
) -> Iterator[Connect]:
    """Serve one checkpoint for the whole team, or ``{robot: checkpoint}``, each loaded with ``load``;
    yields ``connect(name)``. Servers listen on 127.0.0.1 (free ports) and stop on exit. Policies are loaded
    on the torch thread that runs their batches (``chorus.compute``)."""
    from chorus.serving.server import PolicyServer

    per_robot = dict(checkpoints) if isinstance(checkpoints, Mapping) else None
    paths = sorted({str(p) for p in per_robot.values()}) if per_robot else [str(checkpoints)]
    servers: dict[str, tuple[PolicyServer, int]] = {}
    try:
        for path in paths:
            server = PolicyServer(compute.run(load, path), port=0, api_key=api_key)
            servers[path] = (server, server.start_in_thread())

        def connect(name: str) -> PolicyClient:
            path = str(per_robot[name]) if per_robot and name in per_robot else paths[0]
            return PolicyClient("127.0.0.1", servers[path][1], robot=name, api_key=api_key)

        yield connect
    finally:
        for server, _ in servers.values():
            server.stop()


def evaluate(
    task: str,
    connect: Connect,
    settings: EvalSettings,
    *,
    deployment: Deployment = DECENTRALIZED,
    video: Path | None = None,
    caption: str = "decentralized",
    on_episode: Callable[[EpisodeReport], None] | None = None,
) -> list[EpisodeReport]:
    """Run every scene of ``settings`` (clean ones first, then those with distractors), the first with a
    video when ``video`` is given."""
    reports = []
    for i, (seed, distractors) in enumerate(settings.scenes()):
        sink, close = video_sink(video, task, caption) if (video is not None and i == 0) else (None, None)
        try:
            rep = run_rollout(
                task, connect, settings, seed=seed, distractors=distractors, deployment=deployment, frame_sink=sink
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
