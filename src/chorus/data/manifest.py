"""The team manifest (``team.json``): which robots form the team and how their streams line up.

A team dataset is one LeRobot v3.0 dataset per robot plus this manifest::

    <team>/team.json
    <team>/robots/<robot>/meta/info.json ...   (one LeRobot dataset per robot, its own fps and features)
    <team>/norm_stats.json                     (written by `chorus data stats`)

Rule: episode ``i`` of every robot's dataset is the same team episode ``i``. Each team episode records
every robot's stream start on a shared clock (seconds), so streams of different rates can be aligned:
robot r's frame k of episode i happened at ``start_time[r] + timestamp_k``.
The manifest is the team's commit record: robot datasets may hold trailing episodes that a crash left
uncommitted; readers use only the episodes listed here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chorus.data.lerobot_v3 import atomic_write_json, read_json
from chorus.embodiments import EmbodimentSpec, resolve_embodiment
from chorus.errors import ChorusError, DataError

MANIFEST_NAME = "team.json"
MANIFEST_FORMAT = "chorus.team/v1"
EPISODE_RULE = "index"  # episode i of every robot is team episode i


@dataclass(frozen=True)
class RobotEntry:
    """One robot of the team."""

    name: str  # unique within the team, e.g. "kinova" or "yam_left"
    embodiment: str  # registry key, e.g. "kinova/mobile"
    role: str  # role text of the identity prompt, e.g. "You hold the left handle of the basket."
    dataset: str  # path of its LeRobot dataset, relative to the team root (or absolute)
    fps: int  # its control rate; must equal the dataset's info.json fps
    spec: dict[str, Any] | None = None  # the embodiment spec as recorded (used when it is not registered here)
    cameras: dict[str, str] = field(default_factory=dict)  # spec camera -> dataset camera, when names differ


@dataclass(frozen=True)
class TeamEpisodeEntry:
    """One team episode: every robot's stream start on the shared clock, in seconds."""

    start_time: dict[str, float]


@dataclass(frozen=True)
class TeamManifest:
    team: str  # team name
    task: str  # the task text every robot's prompt ends with
    robots: tuple[RobotEntry, ...]
    episodes: tuple[TeamEpisodeEntry, ...] = ()
    episode_rule: str = EPISODE_RULE

    def with_episode(self, start_time: dict[str, float]) -> TeamManifest:
        return dataclasses.replace(self, episodes=(*self.episodes, TeamEpisodeEntry(dict(start_time))))

    def to_json(self) -> dict[str, Any]:
        return {
            "format": MANIFEST_FORMAT,
            "team": self.team,
            "task": self.task,
            "episode_rule": self.episode_rule,
            "robots": [dataclasses.asdict(r) for r in self.robots],
            "episodes": [{"episode_index": i, "start_time": e.start_time} for i, e in enumerate(self.episodes)],
        }

    def save(self, root: Path) -> None:
        atomic_write_json(Path(root) / MANIFEST_NAME, self.to_json())


def load_manifest(root: str | Path) -> TeamManifest:
    """Read and check ``<root>/team.json`` (structure only; the datasets are checked by TeamDataset)."""
    path = Path(root) / MANIFEST_NAME
    obj = read_json(path, "team manifest")
    if not isinstance(obj, dict):
        raise DataError(path, None, "must be a JSON object")
    if obj.get("format") != MANIFEST_FORMAT:
        raise DataError(path, "format", f"expected '{MANIFEST_FORMAT}', got {obj.get('format')!r}")
    for key in ("team", "task", "robots", "episodes"):
        if key not in obj:
            raise DataError(path, key, "required field is missing")
    if obj.get("episode_rule", EPISODE_RULE) != EPISODE_RULE:
        raise DataError(path, "episode_rule", f"only '{EPISODE_RULE}' (episode i of every robot) is supported")
    robots = []
    for i, r in enumerate(obj["robots"]):
        for key in ("name", "embodiment", "role", "dataset", "fps"):
            if key not in r:
                raise DataError(path, f"robots[{i}].{key}", "required field is missing")
        robots.append(
            RobotEntry(
                name=str(r["name"]),
                embodiment=str(r["embodiment"]),
                role=str(r["role"]),
                dataset=str(r["dataset"]),
                fps=int(r["fps"]),
                spec=r.get("spec"),
                cameras=dict(r.get("cameras") or {}),
            )
        )
    if not robots:
        raise DataError(path, "robots", "a team needs at least one robot")
    names = [r.name for r in robots]
    if len(set(names)) != len(names):
        raise DataError(path, "robots", f"robot names repeat: {names}")
    episodes = []
    for i, e in enumerate(obj["episodes"]):
        st = e.get("start_time", {})
        if set(st) != set(names):
            raise DataError(path, f"episodes[{i}].start_time", f"needs one start time per robot {names}")
        episodes.append(TeamEpisodeEntry({k: float(v) for k, v in st.items()}))
    return TeamManifest(team=str(obj["team"]), task=str(obj["task"]), robots=tuple(robots), episodes=tuple(episodes))


def resolve_robot_spec(entry: RobotEntry, manifest_path: Path) -> EmbodimentSpec:
    """The entry's embodiment: registered here, else the spec stored in the manifest."""
    try:
        return resolve_embodiment(entry.embodiment, entry.spec)
    except ChorusError as e:
        raise DataError(manifest_path, f"robots.{entry.name}.embodiment", str(e)) from None
