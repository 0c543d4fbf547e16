"""Whole-team checks for `chorus data validate`: metadata, numeric data and every camera stream decoded."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from chorus.data.team import TeamDataset
from chorus.data.tuples import decode_episode_frames


@dataclass
class ValidationReport:
    team: str
    robots: dict[str, dict[str, int]]  # robot -> episodes, frames, fps, decoded video frames
    notes: list[str] = field(default_factory=list)  # things worth knowing that are not errors


def validate_team(
    root: str | Path, *, decode_videos: bool = True, progress: Callable[[int, int], None] | None = None
) -> ValidationReport:
    """Open the team with every check and decode each camera stream; raises DataError on the first problem."""
    team = TeamDataset(root, check_videos=True)
    robots: dict[str, dict[str, int]] = {}
    jobs = [(r, e, c) for r in team.robots for e in range(team.num_episodes) for c in r.spec.cameras]
    decoded: dict[str, int] = {r.name: 0 for r in team.robots}
    for i, (r, e, cam) in enumerate(jobs if decode_videos else []):
        ep = r.dataset.episode(e)
        decoded[r.name] += len(decode_episode_frames(ep, r.dataset_camera(cam.name)))
        if progress is not None:
            progress(i + 1, len(jobs))
    for r in team.robots:
        robots[r.name] = {
            "episodes": team.num_episodes,
            "frames": team.num_frames(r.name),
            "fps": r.fps,
            "decoded_frames": decoded[r.name],
        }
    notes = [
        f"robot '{name}' holds {n} uncommitted trailing episode(s) (a crash while saving); they are ignored"
        " and removed when the team is reopened for writing"
        for name, n in team.uncommitted_episodes().items()
    ]
    return ValidationReport(team.name, robots, notes)
