"""Render a rollout to mp4: every robot's own views tiled beside a third-person view, with the score.

One video frame per tick of the fastest robot; a slower robot's views repeat between its ticks.
"""

from __future__ import annotations

import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from chorus.data.video import PREVIEW, VideoEncoder
from chorus.sim.team import Controller, SimTeam, run_episode, scripted_controllers

TILE = 160  # px per robot view in the video
OVERVIEW = (2 * TILE, 2 * TILE)


def _tile(img: np.ndarray) -> np.ndarray:
    return np.asarray(Image.fromarray(img).resize((TILE, TILE), Image.NEAREST))


def compose(team: SimTeam, views: dict[str, dict[str, np.ndarray]], caption: str) -> np.ndarray:
    """[overview | robot 1 views | robot 2 views ...], captions burned in. Returns (H, W, 3) uint8."""
    overview = team.world.render("overview", *OVERVIEW)
    columns = [overview]
    for imgs in views.values():
        col = [_tile(imgs[c]) for c in sorted(imgs, key=lambda c: c != "top")]
        while len(col) < 2:
            col.append(np.zeros((TILE, TILE, 3), np.uint8))
        columns.append(np.concatenate(col[:2], axis=0))
    frame = Image.fromarray(np.concatenate(columns, axis=1))
    draw = ImageDraw.Draw(frame)
    lines = textwrap.wrap(caption, width=OVERVIEW[1] // 7)
    for i, line in enumerate(lines):
        draw.text((6, 4 + 12 * i), line, fill=(255, 255, 255))
    x = OVERVIEW[1]
    for name, imgs in views.items():
        draw.text((x + 4, 4), f"{name}: {', '.join(sorted(imgs, key=lambda c: c != 'top'))}", fill=(255, 255, 0))
        x += TILE
    return np.asarray(frame)


def play(
    team: SimTeam,
    out: str | Path,
    *,
    controllers: dict[str, Controller] | None = None,
    progress: Callable[[float], None] | None = None,
    seconds: float | None = None,
) -> float:
    """Roll out (scripted operators by default) and write the video; returns the score."""
    controllers = controllers or scripted_controllers(team)
    fps = int(max(h.control_hz for h in team.handles.values()))
    latest: dict[str, dict[str, np.ndarray]] = {n: h.observe()["images"] for n, h in team.handles.items()}
    size = compose(team, latest, "").shape
    enc = VideoEncoder(Path(out), height=size[0], width=size[1], fps=fps, **PREVIEW)
    every = {n: round(fps / h.control_hz) for n, h in team.handles.items()}
    tick = {"k": 0}

    def on_tick(t: float, tm: SimTeam) -> None:
        k = tick["k"]
        for n, h in tm.handles.items():
            if k % every[n] == 0:
                latest[n] = h.observe()["images"]
        o = tm.task.outcome
        caption = f"{tm.task.name}  t={t:5.2f}s  score so far {tm.task.score():.1f}  " + " ".join(
            f"{key}={int(v)}" for key, v in o.items()
        )
        enc.add(compose(tm, latest, caption))
        tick["k"] += 1
        if progress is not None:
            progress(t)

    try:
        result = run_episode(team, controllers, on_tick=on_tick, horizon_s=seconds)
        final = compose(team, latest, f"{team.task.name}  final score {result.score:.1f}")
        for _ in range(fps):  # hold the last frame for a second
            enc.add(final)
        enc.close()
    except BaseException:
        enc.abort()
        raise
    return result.score
