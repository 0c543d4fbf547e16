"""Whole-team checks for `chorus data validate`: metadata, numeric data and every camera stream decoded."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from chorus.data.lerobot_v3 import INFO_PATH, camera_key
from chorus.data.team import TeamDataset
from chorus.data.tuples import decode_episode_frames
from chorus.data.video import probe
from chorus.errors import DataError

if TYPE_CHECKING:
    from chorus.data.corpus import TupleSource


@dataclass
class ValidationReport:
    team: str
    robots: dict[str, dict[str, int]]  # robot -> episodes, frames, fps, decoded video frames
    notes: list[str] = field(default_factory=list)  # things worth knowing that are not errors


def validate_team(
    root: str | Path, *, decode_videos: bool = True, progress: Callable[[int, int], None] | None = None
) -> ValidationReport:
    """Open the team with every check, compare info.json's totals with the files, check every camera
    stream's header and decode it; raises DataError on the first problem."""
    team = TeamDataset(root, check_videos=True)
    check_totals(team)
    check_video_headers(team)
    robots: dict[str, dict[str, int]] = {}
    jobs = [(r, e, c) for r in team.robots for e in range(team.num_episodes) for c in r.spec.cameras]
    decoded: dict[str, int] = {r.name: 0 for r in team.robots}
    for i, (r, e, cam) in enumerate(jobs if decode_videos else []):
        ep = r.dataset.episode(e)
        frames = decode_episode_frames(ep, r.dataset_camera(cam.name))
        if frames.shape[1:3] != (cam.height, cam.width):
            raise DataError(
                ep.videos[r.dataset_camera(cam.name)].path,
                "video",
                f"frames are {frames.shape[1]}x{frames.shape[2]} but info.json says {cam.height}x{cam.width}",
            )
        decoded[r.name] += len(frames)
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


def check_totals(source: TupleSource) -> None:
    """info.json's ``total_episodes`` and ``total_frames`` of every robot against its episodes and data."""
    for r in source.robots:
        ds, path = r.dataset, r.dataset.root / INFO_PATH
        for key, found in (("total_episodes", ds.num_episodes), ("total_frames", ds.num_frames)):
            said = ds.info.get(key)
            if said != found:
                raise DataError(
                    path,
                    key,
                    f"says {said} but the dataset holds {found} (a crash while saving? reopening it for "
                    "recording repairs the totals)",
                )


def check_video_headers(source: TupleSource) -> int:
    """Open every camera stream file the source's robots use and read its header, without decoding: the
    file opens as a video, its frames have the camera's size, and its recorded duration covers the last
    episode in it. What `chorus train` checks before step 1 (`validate` also decodes every frame).
    -> the number of files checked."""
    needs: dict[Path, tuple[float, float, str, tuple[int, int]]] = {}
    for r in source.robots:
        for e in range(r.dataset.num_episodes):
            ep = r.dataset.episode(e)
            for cam in r.spec.cameras:
                sl = ep.videos[r.dataset_camera(cam.name)]
                end = max(sl.to_timestamp, needs.get(sl.path, (0.0,))[0])
                needs[sl.path] = (end, 1.0 / r.fps, camera_key(cam.name), (cam.height, cam.width))
    for path, (end, frame_s, key, (h, w)) in needs.items():
        got_h, got_w, duration = probe(path)
        if (got_h, got_w) != (h, w):
            raise DataError(path, key, f"frames are {got_h}x{got_w} but info.json says {h}x{w}")
        if duration is not None and duration < end - 1.5 * frame_s:
            raise DataError(path, key, f"the stream lasts {duration:.3f} s but its episodes run to {end:.3f} s")
    return len(needs)
