"""Single-robot corpora: independent LeRobot v3 datasets, one per robot, each episode with its own task.

The pretraining data of the tiny backbone (``chorus sim collect-pretrain``) is such a corpus: unlike a
team, its robots never worked together, so their episodes are not aligned and counts may differ::

    <corpus>/corpus.json                       (which robots, their embodiments and datasets)
    <corpus>/<robot>/meta/info.json ...        (one LeRobot v3.0 dataset per robot)
    <corpus>/norm_stats.json                   (written by `chorus data stats`)

A corpus reads like a team for the tuple dataset, the stats and the sampler: ``robots``,
``episodes_of(robot)``, ``start_time`` (always 0) and ``paired = False``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from chorus.data.lerobot_v3 import atomic_write_json, read_json
from chorus.data.lerobot_v3.reader import LeRobotV3Dataset
from chorus.data.manifest import MANIFEST_NAME, RobotEntry, resolve_robot_spec
from chorus.data.team import TeamDataset, TeamRobot, check_robot
from chorus.embodiments import EmbodimentSpec
from chorus.errors import ChorusError, DataError

CORPUS_NAME = "corpus.json"
CORPUS_FORMAT = "chorus.corpus/v1"


def write_corpus_manifest(
    root: str | Path, name: str, robots: list[tuple[str, EmbodimentSpec, str]], *, scene: dict | None = None
) -> Path:
    """``robots``: (name, spec, role) per robot, whose dataset is ``<root>/<name>``; ``scene``: how its
    scenes were made (``SoloCorpus.scene``, for whoever probes a model trained on it)."""
    root = Path(root)
    entries = [
        dataclasses.asdict(
            RobotEntry(name=n, embodiment=s.key, role=role, dataset=n, fps=int(s.control_hz), spec=s.to_json())
        )
        for n, s, role in robots
    ]
    path = root / CORPUS_NAME
    obj = {"format": CORPUS_FORMAT, "name": name, "robots": entries}
    if scene is not None:
        obj["scene"] = scene
    atomic_write_json(path, obj)
    return path


class SoloCorpus:
    """A single-robot corpus opened for reading (checked robot by robot, like a team)."""

    paired = False

    def __init__(self, root: str | Path, *, check_videos: bool = True) -> None:
        self.root = Path(root)
        path = self.root / CORPUS_NAME
        obj = read_json(path, "corpus manifest")
        if not isinstance(obj, dict) or obj.get("format") != CORPUS_FORMAT:
            raise DataError(path, "format", f"expected '{CORPUS_FORMAT}'")
        self.name = str(obj.get("name", self.root.name))
        scene = obj.get("scene") or {}
        if not isinstance(scene, dict):
            raise DataError(path, "scene", "expected an object")
        self.scene: dict = scene
        self.robots: list[TeamRobot] = []
        for i, r in enumerate(obj.get("robots") or []):
            try:
                entry = RobotEntry(**r)
            except TypeError as e:
                raise DataError(path, f"robots[{i}]", f"malformed entry ({e})") from None
            spec = resolve_robot_spec(entry, path)
            ds = LeRobotV3Dataset(self.root / entry.dataset, check_videos=check_videos)
            check_robot(entry, spec, ds, path)
            if ds.num_episodes == 0:
                raise DataError(ds.root, "total_episodes", f"robot '{entry.name}' has no episodes")
            self.robots.append(TeamRobot(i, entry, spec, ds, task="", task_from_episode=True))
        if not self.robots:
            raise DataError(path, "robots", "a corpus needs at least one robot")

    @property
    def robot_names(self) -> list[str]:
        return [r.name for r in self.robots]

    def robot(self, name: str) -> TeamRobot:
        for r in self.robots:
            if r.name == name:
                return r
        raise ChorusError(f"corpus '{self.name}' has no robot '{name}' (robots: {', '.join(self.robot_names)})")

    def episodes_of(self, robot: str) -> list[int]:
        return list(range(self.robot(robot).dataset.num_episodes))

    def start_time(self, episode: int, robot: str) -> float:
        return 0.0

    def num_frames(self, robot: str) -> int:
        return self.robot(robot).dataset.num_frames

    @property
    def num_episodes(self) -> int:
        return sum(r.dataset.num_episodes for r in self.robots)


TupleSource = TeamDataset | SoloCorpus


def open_source(path: str | Path, *, check_videos: bool = True) -> TupleSource:
    """A team (``team.json``) or a single-robot corpus (``corpus.json``) directory."""
    path = Path(path)
    if (path / MANIFEST_NAME).is_file():
        return TeamDataset(path, check_videos=check_videos)
    if (path / CORPUS_NAME).is_file():
        return SoloCorpus(path, check_videos=check_videos)
    if not path.exists():
        raise ChorusError(f"{path}: no such directory")
    raise ChorusError(
        f"{path}: neither a team dataset ({MANIFEST_NAME}) nor a single-robot corpus ({CORPUS_NAME}); "
        "record one with `chorus sim collect` or `chorus sim collect-pretrain`"
    )
