"""Team datasets: open one (checked robot by robot against the manifest) or record one episode at a time.

>>> import tempfile
>>> from chorus.data.synthetic import write_synthetic_team
>>> root = write_synthetic_team(Path(tempfile.mkdtemp()) / "team", episodes=2, seconds=1.0)
>>> team = TeamDataset(root)
>>> team.num_episodes, [r.name for r in team.robots]
(2, ['kinova', 'yam'])
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

from chorus.data.lerobot_v3 import (
    ACTION_KEY,
    INFO_PATH,
    STATE_KEY,
    Episode,
    EpisodeBuffer,
    LeRobotV3Dataset,
    LeRobotV3Writer,
    camera_key,
)
from chorus.data.manifest import MANIFEST_NAME, RobotEntry, TeamManifest, load_manifest, resolve_robot_spec
from chorus.data.video import DEFAULT_CODEC
from chorus.embodiments import MAX_DIM, EmbodimentSpec
from chorus.errors import ChorusError, DataError

ROBOTS_DIR = "robots"


def identity_prompt(spec: EmbodimentSpec, role: str) -> str:
    """The robot-identifying part of c_r: the embodiment token, then the role (paper §3.2)."""
    return f"{spec.token} {role.strip()}".strip()


def team_prompt(identity: str, task: str) -> str:
    """c_r as the model reads it: the identity prompt in front, then the task text."""
    return f"{identity} Task: {task.strip()}"


@dataclass(frozen=True)
class TeamRobot:
    """One robot of an opened team: its manifest entry, embodiment, dataset and prompt."""

    index: int  # position in the manifest
    entry: RobotEntry
    spec: EmbodimentSpec
    dataset: LeRobotV3Dataset
    task: str
    task_from_episode: bool = False  # corpora: every episode carries its own task text

    @property
    def name(self) -> str:
        return self.entry.name

    @property
    def fps(self) -> int:
        return self.entry.fps

    @property
    def identity(self) -> str:
        return identity_prompt(self.spec, self.entry.role)

    @property
    def prompt(self) -> str:
        """c_r: identity token + role + task text, e.g. ``<YAM> You hold the book out. Task: hand it over``."""
        return team_prompt(self.identity, self.task)

    def prompt_for(self, episode: Episode) -> str:
        """c_r for one episode: the team's task text, or the episode's own (single-robot corpora)."""
        return team_prompt(self.identity, episode.task) if self.task_from_episode else self.prompt

    def task_for(self, episode: Episode) -> str:
        return episode.task if self.task_from_episode else self.task

    def dataset_camera(self, camera: str) -> str:
        """The dataset's name for the spec's camera ``camera``."""
        return self.entry.cameras.get(camera, camera)


class TeamDataset:
    """A team dataset opened for reading. Raises :class:`DataError` (file and field) on the first problem."""

    def __init__(self, root: str | Path, *, check_videos: bool = True) -> None:
        self.root = Path(root)
        if not (self.root / MANIFEST_NAME).is_file():
            raise DataError(
                self.root / MANIFEST_NAME, None, "team manifest is missing (create one with `chorus data team-create`)"
            )
        self.manifest = load_manifest(self.root)
        mpath = self.root / MANIFEST_NAME
        if not self.manifest.episodes:
            raise DataError(mpath, "episodes", "the team has no episodes yet")
        self.robots: list[TeamRobot] = []
        for i, entry in enumerate(self.manifest.robots):
            spec = resolve_robot_spec(entry, mpath)
            ds_root = self.robot_root(entry)
            if not ds_root.is_dir():
                raise DataError(ds_root, f"robots.{entry.name}.dataset", "robot dataset is missing")
            ds = LeRobotV3Dataset(ds_root, check_videos=check_videos)
            check_robot(entry, spec, ds, mpath)
            if ds.num_episodes < len(self.manifest.episodes):
                raise DataError(
                    ds_root / INFO_PATH,
                    "total_episodes",
                    f"robot '{entry.name}' has {ds.num_episodes}"
                    f" episodes but the team manifest lists {len(self.manifest.episodes)}",
                )
            self.robots.append(TeamRobot(i, entry, spec, ds, self.manifest.task))

    def robot_root(self, entry: RobotEntry) -> Path:
        p = Path(entry.dataset)
        return p if p.is_absolute() else self.root / p

    @property
    def name(self) -> str:
        return self.manifest.team

    @property
    def num_episodes(self) -> int:
        return len(self.manifest.episodes)

    def robot(self, name: str) -> TeamRobot:
        for r in self.robots:
            if r.name == name:
                return r
        raise ChorusError(f"team '{self.name}' has no robot '{name}' (robots: {', '.join(self.robot_names)})")

    @property
    def robot_names(self) -> list[str]:
        return [r.name for r in self.robots]

    #: Episode i of every robot is one team episode (a corpus's robots are independent).
    paired = True

    def episodes_of(self, robot: str) -> list[int]:
        """The robot's committed episodes: those the manifest lists."""
        return list(range(self.num_episodes))

    def start_time(self, episode: int, robot: str) -> float:
        return self.manifest.episodes[episode].start_time[robot]

    def num_frames(self, robot: str) -> int:
        ds = self.robot(robot).dataset
        return sum(ds.episode(i).length for i in self.episodes_of(robot))

    def uncommitted_episodes(self) -> dict[str, int]:
        """Trailing robot episodes beyond the manifest (left by a crash between robots' saves)."""
        return {
            r.name: r.dataset.num_episodes - self.num_episodes
            for r in self.robots
            if r.dataset.num_episodes > self.num_episodes
        }


def check_robot(entry: RobotEntry, spec: EmbodimentSpec, ds: LeRobotV3Dataset, mpath: Path) -> None:
    info = ds.root / INFO_PATH
    if ds.fps != entry.fps:
        raise DataError(info, "fps", f"is {ds.fps} but the team manifest says {entry.fps} for '{entry.name}'")
    if abs(spec.control_hz - entry.fps) > 1e-6:
        raise DataError(
            mpath,
            f"robots.{entry.name}.fps",
            f"is {entry.fps} but embodiment '{spec.key}' runs at {spec.control_hz:g} Hz",
        )
    # Dimension names may differ (a real recording names motors); counts and order are what must agree.
    for key, dim in ((ACTION_KEY, spec.action_dim), (STATE_KEY, spec.state_dim)):
        n = int(ds.info["features"][key]["shape"][0])
        if n > MAX_DIM:
            raise DataError(info, f"features.{key}.shape", f"{n} dims is more than the {MAX_DIM} the model takes")
        if n != dim:
            raise DataError(info, f"features.{key}.shape", f"{n} dims but embodiment '{spec.key}' has {dim}")
    for cam in spec.cameras:
        dcam = entry.cameras.get(cam.name, cam.name)
        if dcam not in ds.cameras:
            raise DataError(
                info,
                f"features.{camera_key(dcam)}",
                f"camera stream of '{entry.name}' is missing (dataset has {sorted(ds.cameras) or 'none'})",
            )
        if ds.cameras[dcam] != (cam.height, cam.width):
            h, w = ds.cameras[dcam]
            raise DataError(
                info,
                f"features.{camera_key(dcam)}.shape",
                f"is {h}x{w} but embodiment '{spec.key}' says {cam.height}x{cam.width}",
            )


# ------------------------------------------------------------------------------------------------ writer
class TeamEpisode:
    """One team episode being recorded: a buffer per robot, each filled at that robot's own rate."""

    def __init__(self, buffers: dict[str, EpisodeBuffer]) -> None:
        self.buffers = buffers

    def __getitem__(self, robot: str) -> EpisodeBuffer:
        return self.buffers[robot]

    def discard(self) -> None:
        for b in self.buffers.values():
            b.discard()


class TeamWriter:
    """Records team episodes: one LeRobot writer per robot and the manifest as the commit record.

    >>> import tempfile
    >>> import numpy as np
    >>> from chorus.embodiments import Camera, get_embodiment
    >>> spec = get_embodiment("kinova/arm").with_cameras(Camera("top", 16, 16), Camera("wrist", 16, 16))
    >>> w = TeamWriter.create(Path(tempfile.mkdtemp()) / "t", team="solo", task="wave",
    ...                       robots=[("kinova", spec, "You wave.")])
    >>> ep = w.start_episode()
    >>> ep["kinova"].add_frame(state=np.zeros(8), action=np.zeros(8),
    ...     images={"top": np.zeros((16, 16, 3), np.uint8), "wrist": np.zeros((16, 16, 3), np.uint8)})
    >>> w.save_episode(ep, start_time={"kinova": 0.0})
    0
    """

    def __init__(self, root: Path, manifest: TeamManifest, writers: dict[str, LeRobotV3Writer]) -> None:
        self.root, self.manifest, self.writers = root, manifest, writers

    @classmethod
    def create(
        cls,
        root: str | Path,
        *,
        team: str,
        task: str,
        robots: list[tuple[str, EmbodimentSpec, str]],
        codec: str = DEFAULT_CODEC,
        env_state_names: list[str] | None = None,
    ) -> TeamWriter:
        """``robots``: (name, embodiment spec, role) per robot. ``env_state_names``: every robot's frames also
        carry ``observation.environment_state`` with these entries (privileged simulator state)."""
        root = Path(root)
        if (root / MANIFEST_NAME).exists():
            raise DataError(root / MANIFEST_NAME, None, "a team dataset already exists here; use TeamWriter.open")
        entries, writers = [], {}
        for name, spec, role in robots:
            if float(spec.control_hz) != int(spec.control_hz):
                raise DataError(None, f"{spec.key}.control_hz", "LeRobot datasets need an integer rate")
            rel = f"{ROBOTS_DIR}/{name}"
            writers[name] = LeRobotV3Writer.for_spec(root / rel, spec, codec, env_state_names=env_state_names)
            entries.append(
                RobotEntry(
                    name=name,
                    embodiment=spec.key,
                    role=role,
                    dataset=rel,
                    fps=int(spec.control_hz),
                    spec=spec.to_json(),
                )
            )
        manifest = TeamManifest(team=team, task=task, robots=tuple(entries))
        manifest.save(root)
        return cls(root, manifest, writers)

    @classmethod
    def open(cls, root: str | Path, codec: str = DEFAULT_CODEC) -> TeamWriter:
        """Reopen to append; robot episodes beyond the manifest (a crash mid-commit) are removed."""
        root = Path(root)
        manifest = load_manifest(root)
        writers = {}
        for r in manifest.robots:
            p = Path(r.dataset)
            w = LeRobotV3Writer.open(p if p.is_absolute() else root / p, codec=codec)
            w.truncate(len(manifest.episodes))
            writers[r.name] = w
        return cls(root, manifest, writers)

    @property
    def num_episodes(self) -> int:
        return len(self.manifest.episodes)

    def start_episode(self) -> TeamEpisode:
        return TeamEpisode({name: w.start_episode(self.manifest.task) for name, w in self.writers.items()})

    def save_episode(self, episode: TeamEpisode, start_time: dict[str, float] | None = None) -> int:
        """Commit every robot's stream, then the manifest entry. Empty robot streams are refused."""
        empty = [name for name, b in episode.buffers.items() if len(b) == 0]
        if empty:
            episode.discard()
            raise DataError(self.root, "episode", f"robot(s) {empty} recorded no frames; episode discarded")
        start_time = start_time or dict.fromkeys(self.writers, 0.0)
        if set(start_time) != set(self.writers):
            episode.discard()
            raise DataError(self.root, "start_time", f"needs one start time per robot {list(self.writers)}")
        index = self.num_episodes
        try:
            for name, w in self.writers.items():
                got = w.save_episode(episode[name])
                if got != index:
                    raise DataError(w.root, "episode_index", f"expected episode {index}, robot wrote {got}")
        except BaseException:
            episode.discard()
            # Roll back robots that already committed, so the datasets stay aligned with the manifest.
            for w in self.writers.values():
                with contextlib.suppress(Exception):
                    w.truncate(index)
            raise
        self.manifest = self.manifest.with_episode(start_time)
        self.manifest.save(self.root)
        return index

    def finalize(self) -> TeamDataset:
        """Finalize every robot's dataset (exact stats) and return the team opened for reading."""
        for w in self.writers.values():
            w.finalize()
        return TeamDataset(self.root)
