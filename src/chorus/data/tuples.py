"""Per-robot training tuples (o_r^t, A_r^t, c_r), pooled over all robots of a team (paper §3.1).

Every tuple holds exactly one robot's data: its own cameras and state at its own frame t, its own next
H actions at its own rate, and its own identity prompt. Nothing from a teammate is ever read.

>>> import tempfile
>>> from chorus.data.synthetic import write_synthetic_team
>>> from chorus.data.team import TeamDataset
>>> team = TeamDataset(write_synthetic_team(Path(tempfile.mkdtemp()) / "t", episodes=2, seconds=1.0))
>>> ds = TeamTupleDataset(team, compute_team_stats(team), TupleConfig(horizon=8, image_hw=(32, 32)))
>>> item = ds[0]
>>> item["robot"], tuple(item["actions"].shape), tuple(item["images"]["top"].shape)
('kinova', (8, 32), (32, 32, 3))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from rich.progress import Progress

from chorus.data.corpus import SoloCorpus
from chorus.data.lerobot_v3 import Episode
from chorus.data.stats import NORM_STATS_NAME, RobotStats, compute_team_stats, load_stats
from chorus.data.team import TeamDataset, TeamRobot
from chorus.data.video import VideoReader, decode_all
from chorus.errors import ChorusError, DataError
from chorus.transforms import MIN_SCALE, NormMode, RobotPipeline, team_slots

FrameSource = Literal["video", "memory"]


@dataclass(frozen=True)
class TupleConfig:
    """How tuples are cut and transformed."""

    horizon: int = 50  # H: action chunk length, in the robot's own control steps (the paper trains with 50)
    image_hw: tuple[int, int] | None = None  # (height, width) every image slot is resized to; None: largest camera
    norm_mode: NormMode = "quantile"  # quantile -> [-1, 1] (π0.5) or zscore
    min_spread: float = MIN_SCALE  # dims whose spread is below this (data units) are only shifted
    delta_groups: tuple[str, ...] = ()  # action groups relative to the state (stats must be delta stats)
    blind: bool = False  # every image slot absent (the no-image ablation)
    frame_source: FrameSource = "video"  # decode frames from mp4 per tuple, or decode every episode once into memory
    memory_budget_gb: float = 8.0  # refuse to cache more decoded frames than this


def action_chunk(ep: Episode, k: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """A_r^t from frame ``k``: the next ``horizon`` actions (H, action_dim), and which of them lie past the
    episode's end (H,) bool. Those repeat the last action and are flagged, as LeRobot's ``action_is_pad``."""
    idx = np.arange(k, k + horizon)
    is_pad = idx >= ep.length
    return ep.action[np.minimum(idx, ep.length - 1)], is_pad


def decode_episode_frames(ep: Episode, cam: str) -> np.ndarray:
    """All frames of one camera of one episode, (T, H, W, 3) uint8; a short stream is a data error."""
    sl = ep.videos[cam]
    frames = decode_all(sl.path, sl.from_timestamp, sl.to_timestamp)
    if len(frames) < ep.length:
        raise DataError(
            sl.path,
            "video",
            f"episode {ep.index} has {ep.length} frames but the stream only {len(frames)} (truncated?)",
        )
    return frames[: ep.length]


class EpisodeFrames:
    """Camera frames of one robot's episode frame: decoded from video, or from an in-memory cache."""

    def __init__(self, mode: FrameSource) -> None:
        self.mode = mode
        self.reader = VideoReader()
        self.cache: dict[tuple[int, int, str], np.ndarray] = {}

    def get(self, robot: TeamRobot, ep: Episode, k: int) -> dict[str, np.ndarray]:
        out = {}
        for cam in robot.spec.cameras:
            dcam = robot.dataset_camera(cam.name)
            if self.mode == "memory":
                out[cam.name] = self.episode(robot, ep, dcam)[k]
            else:
                sl = ep.videos[dcam]
                out[cam.name] = self.reader.read(sl.path, [sl.from_timestamp + ep.timestamps[k]])[0]
        return out

    def clear(self) -> None:
        """Drop every decoded episode (to bound memory when episodes are visited once, in order)."""
        self.cache.clear()

    def episode(self, robot: TeamRobot, ep: Episode, dcam: str) -> np.ndarray:
        """The episode's frames of dataset camera ``dcam``, decoded once and kept."""
        key = (robot.index, ep.index, dcam)
        if key not in self.cache:
            self.cache[key] = decode_episode_frames(ep, dcam)
        return self.cache[key]


class TeamTupleDataset(torch.utils.data.Dataset):
    """All robots' tuples of a team, as a torch Dataset. Tuples of robot r occupy ``robot_ranges[r]``.

    An item: ``robot`` (name), ``robot_index``, ``episode_index``, ``frame_index``, ``time`` (shared clock, s),
    ``prompt`` (c_r), ``identity``, ``task``, ``state`` (32,), ``state_dim_mask`` (32,), ``actions`` (H, 32),
    ``action_dim_mask`` (32,), ``action_is_pad`` (H,), ``images`` {slot: (h, w, 3) uint8}, ``image_masks``
    {slot: bool}. Vectors are normalised with the robot's own stats and zero-padded to 32.
    """

    def __init__(
        self,
        team: TeamDataset | SoloCorpus,
        stats: dict[str, RobotStats] | None = None,
        config: TupleConfig = TupleConfig(),
        *,
        episodes: list[int] | dict[str, list[int]] | None = None,
        look_norm: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> None:
        """``look_norm``: {robot: (mean, std)} of ``observation.environment_state``; given, every item has a
        ``look_target`` (k,) normalised with it, for training's image read-out."""
        if config.horizon < 1:
            raise ChorusError(f"horizon must be at least 1, got {config.horizon}")
        self.team, self.config = team, config
        self.look_norm = look_norm
        if stats is None:
            stats = load_stats(Path(team.root) / NORM_STATS_NAME)
        missing = [r.name for r in team.robots if r.name not in stats]
        if missing:
            raise ChorusError(
                f"norm stats have no entry for robot(s) {missing}; recompute them with `chorus data stats {team.root}`"
            )
        self.stats = stats
        specs = [r.spec for r in team.robots]
        self.slots = team_slots(specs)
        hw = config.image_hw or max(((c.height, c.width) for s in specs for c in s.cameras), key=lambda x: x[0] * x[1])
        self.image_hw = (int(hw[0]), int(hw[1]))
        self.pipelines = [
            RobotPipeline(
                r.spec,
                stats[r.name],
                slots=self.slots,
                image_hw=self.image_hw,
                norm_mode=config.norm_mode,
                min_spread=config.min_spread,
                delta_groups=config.delta_groups,
                blind=config.blind,
            )
            for r in team.robots
        ]
        self.robot_episodes = self._episode_lists(episodes)
        rows, self.robot_ranges, total = [], {}, 0
        for r in team.robots:
            start = total
            for e in self.robot_episodes[r.name]:
                n = r.dataset.episode(e).length
                rows.append(np.stack([np.full(n, r.index), np.full(n, e), np.arange(n)], axis=1))
                total += n
            self.robot_ranges[r.name] = (start, total)
        if total == 0:
            raise ChorusError(f"{team.root}: the selected episodes hold no frames; nothing to train on")
        self._index = np.concatenate(rows).astype(np.int64)  # (N, 3): robot, episode, frame
        self._frames = EpisodeFrames(config.frame_source)
        if config.frame_source == "memory":
            self._check_budget()

    def _episode_lists(self, episodes: list[int] | dict[str, list[int]] | None) -> dict[str, list[int]]:
        """Per robot, the episodes to cut tuples from (a list applies to every robot of a team)."""
        out = {}
        for r in self.team.robots:
            have = self.team.episodes_of(r.name)
            if episodes is None:
                chosen = have
            elif isinstance(episodes, dict):
                chosen = list(episodes.get(r.name, []))
            else:
                chosen = list(episodes)
            bad = sorted(set(chosen) - set(have))
            if bad:
                raise ChorusError(f"episodes {bad} are out of range for robot '{r.name}' (it has {len(have)})")
            out[r.name] = chosen
        return out

    @property
    def episodes(self) -> list[int]:
        """The team episodes used (robots of a team share them); for a corpus, the first robot's."""
        return self.robot_episodes[self.team.robots[0].name]

    def __len__(self) -> int:
        return len(self._index)

    def robot_counts(self) -> dict[str, int]:
        return {name: b - a for name, (a, b) in self.robot_ranges.items()}

    def start_times(self) -> np.ndarray:
        """(N,) each tuple's start within its episode, s (its frame over its robot's rate)."""
        fps = np.array([float(r.fps) for r in self.team.robots])
        return self._index[:, 2] / fps[self._index[:, 0]]

    def at_frame(self, robot: str, frame: int) -> np.ndarray:
        """Indices of ``robot``'s tuples that start at ``frame`` of an episode (one per episode that long)."""
        names = [t.name for t in self.team.robots]
        if robot not in names:
            raise ChorusError(f"no robot '{robot}' in this dataset (robots: {names})")
        r = names.index(robot)
        return np.flatnonzero((self._index[:, 0] == r) & (self._index[:, 2] == frame))

    def tuple_index(self, robot: str, episode: int, frame: int) -> int:
        """The index of ``robot``'s tuple that starts at ``frame`` of ``episode``."""
        hits = [int(i) for i in self.at_frame(robot, frame) if self._index[i, 1] == episode]
        if not hits:
            raise ChorusError(f"robot '{robot}' has no tuple at frame {frame} of episode {episode} in this dataset")
        return hits[0]

    def locate(self, i: int) -> tuple[TeamRobot, Episode, int]:
        r, e, k = (int(v) for v in self._index[i])
        robot = self.team.robots[r]
        return robot, robot.dataset.episode(e), k

    def raw(self, i: int) -> dict[str, Any]:
        """Tuple ``i`` before transforms: the robot's own state, H actions (edge-repeated) and camera frames."""
        robot, ep, k = self.locate(i)
        actions, is_pad = action_chunk(ep, k, self.config.horizon)
        return {
            "robot": robot,
            "episode": ep,
            "frame_index": k,
            "state": ep.state[k],
            "actions": actions,
            "action_is_pad": is_pad,
            "images": self.views(robot, ep, k),
        }

    def views(self, robot: TeamRobot, ep: Episode, k: int) -> dict[str, np.ndarray]:
        """Frame ``k`` of every camera of ``robot`` in episode ``ep``, {camera: (H, W, 3) uint8}."""
        return self._frames.get(robot, ep, k)

    def __getitem__(self, i: int) -> dict[str, Any]:
        raw = self.raw(i)
        robot: TeamRobot = raw["robot"]
        ep: Episode = raw["episode"]
        out = self.pipelines[robot.index].inputs(raw)
        extra = {}
        if self.look_norm is not None:
            if ep.env_state is None:
                raise ChorusError(f"robot '{robot.name}' episode {ep.index} has no observation.environment_state")
            mean, std = self.look_norm[robot.name]
            look = (ep.env_state[raw["frame_index"]] - mean) / std
            extra["look_target"] = torch.from_numpy(look.astype(np.float32))
        return {
            "robot": robot.name,
            "robot_index": robot.index,
            "episode_index": ep.index,
            "frame_index": raw["frame_index"],
            "time": float(self.team.start_time(ep.index, robot.name) + ep.timestamps[raw["frame_index"]]),
            "prompt": robot.prompt_for(ep),
            "identity": robot.identity,
            "task": robot.task_for(ep),
            "state": torch.from_numpy(out["state"]),
            "state_dim_mask": torch.from_numpy(out["state_dim_mask"]),
            "actions": torch.from_numpy(out["actions"]),
            "action_dim_mask": torch.from_numpy(out["action_dim_mask"]),
            "action_is_pad": torch.from_numpy(raw["action_is_pad"]),
            "images": {s: torch.from_numpy(v) for s, v in out["images"].items()},
            "image_masks": {s: torch.tensor(v) for s, v in out["image_masks"].items()},
            **extra,
        }

    def cache_bytes(self) -> int:
        """Memory the in-memory frame cache needs for these episodes (all cameras, uint8)."""
        total = 0
        for r in self.team.robots:
            per_frame = sum(c.height * c.width * 3 for c in r.spec.cameras)
            total += per_frame * sum(r.dataset.episode(e).length for e in self.robot_episodes[r.name])
        return total

    def _check_budget(self) -> None:
        need = self.cache_bytes()
        if need > self.config.memory_budget_gb * 2**30:
            raise ChorusError(
                f"caching frames needs {need / 2**30:.1f} GiB, above memory_budget_gb="
                f"{self.config.memory_budget_gb}; use frame_source='video' or raise the budget"
            )

    def preload(self, *, show_progress: bool = True) -> None:
        """Decode every episode's frames into memory (before DataLoader workers fork, so they share it)."""
        self._check_budget()
        self._frames.mode = "memory"
        jobs = [(r, e, c) for r in self.team.robots for e in self.robot_episodes[r.name] for c in r.spec.cameras]
        with Progress(disable=not show_progress, transient=True) as bar:
            task = bar.add_task("decoding frames", total=len(jobs))
            for r, e, c in jobs:
                self._frames.episode(r, r.dataset.episode(e), r.dataset_camera(c.name))
                bar.advance(task)


def split_source(
    source: TeamDataset | SoloCorpus, val_fraction: float, seed: int = 0
) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Train/validation episodes per robot: whole team episodes for a team (the same for every robot),
    each robot's own episodes for a corpus."""
    if source.paired:
        train, val = split_episodes(source.num_episodes, val_fraction, seed)
        return {r: list(train) for r in source.robot_names}, {r: list(val) for r in source.robot_names}
    train_d, val_d = {}, {}
    for i, r in enumerate(source.robot_names):
        train_d[r], val_d[r] = split_episodes(len(source.episodes_of(r)), val_fraction, seed + i)
    return train_d, val_d


def split_episodes(num_episodes: int, val_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Hold out whole team episodes (never frames of a seen episode) for validation."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(num_episodes)
    n_val = round(num_episodes * val_fraction) if num_episodes > 1 else 0
    n_val = min(max(n_val, 1 if val_fraction > 0 and num_episodes > 1 else 0), num_episodes - 1)
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


__all__ = ["TeamTupleDataset", "TupleConfig", "compute_team_stats", "split_episodes", "split_source"]
