"""Crash-safe episode writer for one robot's LeRobot v3.0 dataset."""

from __future__ import annotations

import contextlib
import json
import shutil
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from chorus.data.lerobot_v3 import layout
from chorus.data.lerobot_v3.layout import (
    ACTION_KEY,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_MB,
    DATA_PATH,
    ENV_STATE_KEY,
    EPISODES_PATH,
    IMAGE_PREFIX,
    INFO_PATH,
    STAGING_DIR,
    STATE_KEY,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_FILES_SIZE_MB,
    VIDEO_PATH,
    _array_stats,
    _chunk_file,
    _hf_features,
    _image_stats,
    _stats_to_json,
    _tasks_table,
    aggregate_stats,
    camera_key,
    make_features,
)
from chorus.data.lerobot_v3.reader import LeRobotV3Dataset
from chorus.data.video import DEFAULT_CODEC, VideoEncoder
from chorus.errors import DataError

if TYPE_CHECKING:
    from chorus.embodiments import EmbodimentSpec


class EpisodeBuffer:
    """Frames of one episode being recorded; camera frames are encoded to temporary files as they arrive."""

    def __init__(self, writer: LeRobotV3Writer, task: str) -> None:
        self.writer = writer
        self.task = task
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.env_states: list[np.ndarray] = []
        self.timestamps: list[float] = []
        self.staging = writer.root / STAGING_DIR / uuid.uuid4().hex[:12]
        self.staging.mkdir(parents=True)
        self._encoders = {
            cam: VideoEncoder(self.staging / f"{cam}.mp4", height=h, width=w, fps=writer.fps, codec=writer.codec)
            for cam, (h, w) in writer.cameras.items()
        }
        self._image_samples: dict[str, list[np.ndarray]] = {cam: [] for cam in writer.cameras}

    def __len__(self) -> int:
        return len(self.states)

    def add_frame(
        self,
        *,
        state: np.ndarray,
        action: np.ndarray,
        images: dict[str, np.ndarray],
        timestamp: float | None = None,
        env_state: np.ndarray | None = None,
    ) -> None:
        """Append one control step: the robot's state, its commanded action and one frame per camera (and the
        environment state, exactly when the dataset declares it)."""
        w = self.writer
        state = np.asarray(state, dtype=np.float32)
        action = np.asarray(action, dtype=np.float32)
        if (env_state is None) != (not w.env_state_names):
            has = "declares" if w.env_state_names else "does not declare"
            raise DataError(None, ENV_STATE_KEY, f"the dataset {has} it; every frame must match")
        if env_state is not None:
            env_state = np.asarray(env_state, dtype=np.float32)
            if env_state.shape != (len(w.env_state_names),):
                want = len(w.env_state_names)
                raise DataError(None, ENV_STATE_KEY, f"expected shape ({want},), got {env_state.shape}")
            if not np.isfinite(env_state).all():
                raise DataError(None, ENV_STATE_KEY, f"frame {len(self)} contains NaN or inf")
        if state.shape != (len(w.state_names),):
            raise DataError(None, STATE_KEY, f"expected shape ({len(w.state_names)},), got {state.shape}")
        if action.shape != (len(w.action_names),):
            raise DataError(None, ACTION_KEY, f"expected shape ({len(w.action_names)},), got {action.shape}")
        for key, arr in ((STATE_KEY, state), (ACTION_KEY, action)):
            if not np.isfinite(arr).all():
                raise DataError(None, key, f"frame {len(self)} contains NaN or inf")
        if set(images) != set(w.cameras):
            raise DataError(None, "images", f"expected cameras {sorted(w.cameras)}, got {sorted(images)}")
        t = len(self) / w.fps if timestamp is None else float(timestamp)
        if self.timestamps and not t > self.timestamps[-1]:
            raise DataError(None, "timestamp", f"frame {len(self)}: {t} is not after {self.timestamps[-1]}")
        for cam, frame in images.items():
            self._encoders[cam].add(np.asarray(frame))
            if len(self) % 4 == 0:
                self._image_samples[cam].append(np.asarray(frame))
        self.states.append(state)
        self.actions.append(action)
        if env_state is not None:
            self.env_states.append(env_state)
        self.timestamps.append(t)

    def discard(self) -> None:
        for enc in self._encoders.values():
            enc.abort()
        shutil.rmtree(self.staging, ignore_errors=True)

    def _finish(self) -> dict[str, Path]:
        for enc in self._encoders.values():
            enc.close()
        return {cam: self.staging / f"{cam}.mp4" for cam in self._encoders}


class LeRobotV3Writer:
    """Writes one robot's episodes as a LeRobot v3.0 dataset.

    >>> import tempfile
    >>> root = Path(tempfile.mkdtemp()) / "arm"
    >>> w = LeRobotV3Writer.create(root, fps=10, state_names=["x"], action_names=["x"],
    ...                            cameras={"top": (16, 16)}, robot_type="toy/arm")
    >>> ep = w.start_episode("reach")
    >>> for t in range(5):
    ...     ep.add_frame(state=[t], action=[t + 1], images={"top": np.zeros((16, 16, 3), np.uint8)})
    >>> w.save_episode(ep)
    0
    >>> LeRobotV3Dataset(root).num_episodes
    1
    """

    def __init__(
        self,
        root: Path,
        info: dict[str, Any],
        tasks: list[str],
        episodes: list[dict[str, Any]],
        episode_stats: list[dict[str, dict[str, np.ndarray]]],
        codec: str,
    ) -> None:
        self.root = root
        self.info = info
        self.tasks = tasks
        self.episodes = episodes
        self.episode_stats = episode_stats
        self.codec = codec
        feats = info["features"]
        self.fps = int(info["fps"])
        self.state_names = list(feats[STATE_KEY]["names"])
        self.action_names = list(feats[ACTION_KEY]["names"])
        self.env_state_names = list(feats[ENV_STATE_KEY]["names"]) if ENV_STATE_KEY in feats else []
        self.cameras = {
            k[len(IMAGE_PREFIX) :]: (v["shape"][0], v["shape"][1]) for k, v in feats.items() if v["dtype"] == "video"
        }

    @classmethod
    def create(
        cls,
        root: str | Path,
        *,
        fps: int,
        state_names: list[str],
        action_names: list[str],
        cameras: dict[str, tuple[int, int]],
        robot_type: str | None = None,
        codec: str = DEFAULT_CODEC,
        env_state_names: list[str] | None = None,
    ) -> LeRobotV3Writer:
        """Start a new, empty dataset at ``root`` (which must not exist or be empty). ``env_state_names``:
        record ``observation.environment_state`` with these entries on every frame."""
        root = Path(root)
        if root.exists() and any(root.iterdir()):
            raise DataError(root, None, "already exists and is not empty; open it with LeRobotV3Writer.open")
        if int(fps) != fps or fps <= 0:
            raise DataError(root, "fps", f"LeRobot datasets need a positive integer fps, got {fps}")
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": 0,
            "total_frames": 0,
            "total_tasks": 0,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_MB,
            "fps": int(fps),
            "splits": {},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if cameras else None,
            "features": make_features(
                state_names=state_names,
                action_names=action_names,
                cameras=cameras,
                fps=int(fps),
                codec=codec,
                env_state_names=env_state_names,
            ),
        }
        root.mkdir(parents=True, exist_ok=True)
        layout.atomic_write_json(root / INFO_PATH, info)
        return cls(root, info, [], [], [], codec)

    @classmethod
    def for_spec(
        cls,
        root: str | Path,
        spec: EmbodimentSpec,
        codec: str = DEFAULT_CODEC,
        env_state_names: list[str] | None = None,
    ) -> LeRobotV3Writer:
        """A new dataset recording one embodiment: its rate, state/action names and cameras."""
        return cls.create(
            root,
            fps=int(spec.control_hz),
            state_names=spec.state_names,
            action_names=spec.action_names,
            cameras={c.name: (c.height, c.width) for c in spec.cameras},
            robot_type=spec.key,
            codec=codec,
            env_state_names=env_state_names,
        )

    @classmethod
    def open(cls, root: str | Path, codec: str = DEFAULT_CODEC) -> LeRobotV3Writer:
        """Reopen a dataset to append episodes; drops what a crash left half-written."""
        ds = LeRobotV3Dataset(root, check_videos=False, allow_empty=True)
        shutil.rmtree(ds.root / STAGING_DIR, ignore_errors=True)
        episodes = [dict(row) for row in ds.episodes_table.to_pylist()]
        stats = [ds.episode_stats(i) for i in range(ds.num_episodes)]
        writer = cls(ds.root, ds.info, list(ds.tasks), episodes, stats, codec)
        writer._write_meta()  # repairs info totals if a crash struck between the episodes table and info.json
        return writer

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def start_episode(self, task: str) -> EpisodeBuffer:
        if not task:
            raise DataError(self.root, "task", "every episode needs a task text")
        return EpisodeBuffer(self, task)

    def save_episode(self, buffer: EpisodeBuffer) -> int:
        """Commit the buffered episode; returns its episode index. An empty episode is refused."""
        if len(buffer) == 0:
            buffer.discard()
            raise DataError(self.root, "episode", "episode has no frames; record at least one before saving")
        try:
            return self._commit(buffer)
        finally:
            shutil.rmtree(buffer.staging, ignore_errors=True)
            with contextlib.suppress(OSError):
                buffer.staging.parent.rmdir()  # only when no other episode is in flight

    def _commit(self, buffer: EpisodeBuffer) -> int:
        ep = self.num_episodes
        chunk, file = _chunk_file(ep)
        length = len(buffer)
        start = sum(e["length"] for e in self.episodes)
        if buffer.task not in self.tasks:
            self.tasks.append(buffer.task)
        task_index = self.tasks.index(buffer.task)
        states, actions = np.stack(buffer.states), np.stack(buffer.actions)
        ts = np.asarray(buffer.timestamps, dtype=np.float32)
        frame_index = np.arange(length, dtype=np.int64)
        index = start + frame_index
        columns = {
            "index": pa.array(index),
            "episode_index": pa.array(np.full(length, ep, np.int64)),
            "frame_index": pa.array(frame_index),
            "timestamp": pa.array(ts),
            "task_index": pa.array(np.full(length, task_index, np.int64)),
            STATE_KEY: pa.FixedSizeListArray.from_arrays(pa.array(states.reshape(-1)), states.shape[1]),
            ACTION_KEY: pa.FixedSizeListArray.from_arrays(pa.array(actions.reshape(-1)), actions.shape[1]),
        }
        env = np.stack(buffer.env_states) if buffer.env_states else None
        if env is not None:
            columns[ENV_STATE_KEY] = pa.FixedSizeListArray.from_arrays(pa.array(env.reshape(-1)), env.shape[1])
        table = pa.table(columns).replace_schema_metadata(
            {b"huggingface": json.dumps(_hf_features(self.info["features"])).encode()}
        )

        videos = buffer._finish()
        row: dict[str, Any] = {
            "episode_index": ep,
            "tasks": [buffer.task],
            "length": length,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": int(start),
            "dataset_to_index": int(start + length),
        }
        for cam, tmp in videos.items():
            dst = self.root / VIDEO_PATH.format(video_key=camera_key(cam), chunk_index=chunk, file_index=file)
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp.replace(dst)
            row[f"videos/{camera_key(cam)}/chunk_index"] = chunk
            row[f"videos/{camera_key(cam)}/file_index"] = file
            row[f"videos/{camera_key(cam)}/from_timestamp"] = 0.0
            row[f"videos/{camera_key(cam)}/to_timestamp"] = length / self.fps
        layout.atomic_write_parquet(self.root / DATA_PATH.format(chunk_index=chunk, file_index=file), table)

        stats = {
            STATE_KEY: _array_stats(states),
            ACTION_KEY: _array_stats(actions),
            **({ENV_STATE_KEY: _array_stats(env)} if env is not None else {}),
            "timestamp": _array_stats(ts[:, None]),
            "frame_index": _array_stats(frame_index[:, None]),
            "episode_index": _array_stats(np.full((length, 1), ep)),
            "index": _array_stats(index[:, None]),
            "task_index": _array_stats(np.full((length, 1), task_index)),
        }
        for cam, samples in buffer._image_samples.items():
            stats[camera_key(cam)] = _image_stats(np.stack(samples))
        for key, d in stats.items():
            for s, v in d.items():
                row[f"stats/{key}/{s}"] = np.asarray(v).tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0

        self.episodes.append(row)
        self.episode_stats.append(stats)
        self._write_meta()
        return ep

    def finalize(self) -> LeRobotV3Dataset:
        """Close the dataset: exact global stats of state and action in meta/stats.json, staging removed.

        Every saved episode is already readable; per-episode saves keep meta/stats.json up to date with
        count-weighted quantiles, and this replaces those of the numeric features with exact ones.
        """
        shutil.rmtree(self.root / STAGING_DIR, ignore_errors=True)
        if not self.episodes:
            raise DataError(self.root, "episodes", "nothing to finalize: no episode was saved")
        ds = LeRobotV3Dataset(self.root)  # the reader does not use stats.json: it stays valid after the rewrite
        stats = aggregate_stats(self.episode_stats)
        for key, attr in ((STATE_KEY, "state"), (ACTION_KEY, "action")):
            stats[key] = _array_stats(np.concatenate([getattr(ep, attr) for ep in ds]))
        layout.atomic_write_json(self.root / STATS_PATH, _stats_to_json(stats))
        return ds

    def truncate(self, num_episodes: int) -> None:
        """Drop episodes ``num_episodes`` and later (used to roll back a team episode that failed midway)."""
        if num_episodes >= self.num_episodes:
            return
        for row in self.episodes[num_episodes:]:
            paths = [
                self.root / DATA_PATH.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
            ]
            for cam in self.cameras:
                ck = camera_key(cam)
                paths.append(
                    self.root
                    / VIDEO_PATH.format(
                        video_key=ck,
                        chunk_index=row[f"videos/{ck}/chunk_index"],
                        file_index=row[f"videos/{ck}/file_index"],
                    )
                )
            for p in paths:
                p.unlink(missing_ok=True)
        del self.episodes[num_episodes:]
        del self.episode_stats[num_episodes:]
        used = {t for row in self.episodes for t in row["tasks"]}
        self.tasks = [t for t in self.tasks if t in used]
        self._write_meta()

    def _write_meta(self) -> None:
        # The episodes table is the commit point: written after the episode's files, before info.json.
        layout.atomic_write_parquet(self.root / TASKS_PATH, _tasks_table(self.tasks))
        episodes_path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        if self.episodes:
            layout.atomic_write_parquet(episodes_path, pa.Table.from_pylist(self.episodes))
            layout.atomic_write_json(self.root / STATS_PATH, _stats_to_json(aggregate_stats(self.episode_stats)))
        else:
            episodes_path.unlink(missing_ok=True)
            (self.root / STATS_PATH).unlink(missing_ok=True)
        n = self.num_episodes
        self.info.update(
            total_episodes=n,
            total_frames=int(sum(e["length"] for e in self.episodes)),
            total_tasks=len(self.tasks),
            splits={"train": f"0:{n}"} if n else {},
        )
        layout.atomic_write_json(self.root / INFO_PATH, self.info)
