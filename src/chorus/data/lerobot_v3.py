"""LeRobot v3.0 datasets on disk: a crash-safe episode writer and a pyarrow + PyAV reader.

Layout (exactly LeRobot's published v3.0 format, so ``LeRobotDataset`` loads what we write)::

    meta/info.json                               codebase_version "v3.0", fps, features, path templates, totals
    meta/stats.json                              per-feature mean/std/min/max/count/q01/q10/q50/q90/q99
    meta/tasks.parquet                           task strings (pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet     one row per episode: lengths, file locations, per-episode stats
    data/chunk-XXX/file-YYY.parquet              index, episode_index, frame_index, timestamp, task_index, state, action
    videos/<camera key>/chunk-XXX/file-YYY.mp4   one stream per camera

The writer puts each episode in its own data and video files (file index = episode index within a
chunk of ``chunks_size`` files). Every file is written to a temporary name and renamed into place;
the episodes table is rewritten last, so a crash at any point loses at most the episode in flight.
The reader accepts LeRobot's other legal arrangement too (several episodes per file).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from chorus.data.video import DEFAULT_CODEC, VideoEncoder, codec_label
from chorus.errors import DataError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 500
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
STAGING_DIR = ".staging"  # temporary files of the episode in flight; removed on the next open

STATE_KEY = "observation.state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
_EPISODE_COLUMNS = (
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)


# ----------------------------------------------------------------------------------------------- helpers
def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and a rename (readers never see half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with tmp.open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=4, ensure_ascii=False) + "\n").encode())


def atomic_write_parquet(path: Path, table: pa.Table) -> None:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write_bytes(path, sink.getvalue().to_pybytes())


def read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise DataError(path, what, "file is missing")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(path, what, f"is not valid JSON ({e})") from None


def read_parquet(path: Path, what: str) -> pa.Table:
    if not path.is_file():
        raise DataError(path, what, "parquet file is missing")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise DataError(path, what, f"parquet file cannot be read (corrupted?): {e}") from None


def camera_key(camera: str) -> str:
    return IMAGE_PREFIX + camera


def make_features(
    *,
    state_names: list[str],
    action_names: list[str],
    cameras: dict[str, tuple[int, int]],
    fps: int,
    codec: str = DEFAULT_CODEC,
) -> dict[str, dict[str, Any]]:
    """LeRobot feature specs for one robot: state, action, one video per camera, and the index columns."""
    feats: dict[str, dict[str, Any]] = {
        ACTION_KEY: {"dtype": "float32", "shape": [len(action_names)], "names": list(action_names)},
        STATE_KEY: {"dtype": "float32", "shape": [len(state_names)], "names": list(state_names)},
    }
    for name, (h, w) in cameras.items():
        feats[camera_key(name)] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": codec_label(codec),
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    feats.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})
    return feats


def _array_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature stats over axis 0 (x: (N, D) float)."""
    x = x.astype(np.float64)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    qs = np.quantile(x, list(QUANTILES.values()), axis=0)
    out.update({k: qs[i] for i, k in enumerate(QUANTILES)})
    return out


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of frames (N, H, W, 3) uint8 in [0, 1], shaped (3, 1, 1) like LeRobot's."""
    px = frames[:, ::4, ::4].reshape(-1, 3).astype(np.float64) / 255.0
    stats = _array_stats(px)
    return {k: (v.reshape(3, 1, 1) if k != "count" else np.array([len(frames)])) for k, v in stats.items()}


def aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Combine per-episode stats: exact mean/std/min/max/count, count-weighted quantiles (as LeRobot does)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in per_episode[0]:
        eps = [ep[key] for ep in per_episode]
        counts = np.array([float(e["count"][0]) for e in eps])
        w = counts / counts.sum()
        shape = (-1,) + (1,) * (np.asarray(eps[0]["mean"]).ndim)
        means = np.stack([e["mean"] for e in eps])
        mean = (w.reshape(shape) * means).sum(0)
        var = (w.reshape(shape) * (np.stack([e["std"] for e in eps]) ** 2 + (means - mean) ** 2)).sum(0)
        agg = {
            "min": np.stack([e["min"] for e in eps]).min(0),
            "max": np.stack([e["max"] for e in eps]).max(0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([int(counts.sum())]),
        }
        for q in QUANTILES:
            agg[q] = (w.reshape(shape) * np.stack([e[q] for e in eps])).sum(0)
        out[key] = agg
    return out


def _stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def _tasks_table(tasks: list[str]) -> pa.Table:
    """tasks.parquet as pandas writes a DataFrame indexed by task: pandas/LeRobot read the index back."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _hf_features(features: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The ``huggingface`` schema metadata that ``datasets`` writes, so HF/LeRobot loaders see the same types."""
    out: dict[str, Any] = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        value = {"dtype": ft["dtype"], "_type": "Value"}
        out[key] = value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "Sequence"}
    return {"info": {"features": out}}


def _chunk_file(episode_index: int) -> tuple[int, int]:
    return divmod(episode_index, CHUNKS_SIZE)


# ------------------------------------------------------------------------------------------------ writer
class EpisodeBuffer:
    """Frames of one episode being recorded; camera frames are encoded to temporary files as they arrive."""

    def __init__(self, writer: LeRobotV3Writer, task: str) -> None:
        self.writer = writer
        self.task = task
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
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
        self, *, state: np.ndarray, action: np.ndarray, images: dict[str, np.ndarray], timestamp: float | None = None
    ) -> None:
        """Append one control step: the robot's state, its commanded action and one frame per camera."""
        w = self.writer
        state = np.asarray(state, dtype=np.float32)
        action = np.asarray(action, dtype=np.float32)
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
    ) -> LeRobotV3Writer:
        """Start a new, empty dataset at ``root`` (which must not exist or be empty)."""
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
                state_names=state_names, action_names=action_names, cameras=cameras, fps=int(fps), codec=codec
            ),
        }
        root.mkdir(parents=True, exist_ok=True)
        atomic_write_json(root / INFO_PATH, info)
        return cls(root, info, [], [], [], codec)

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
        atomic_write_parquet(self.root / DATA_PATH.format(chunk_index=chunk, file_index=file), table)

        stats = {
            STATE_KEY: _array_stats(states),
            ACTION_KEY: _array_stats(actions),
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
        atomic_write_parquet(self.root / TASKS_PATH, _tasks_table(self.tasks))
        episodes_path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        if self.episodes:
            atomic_write_parquet(episodes_path, pa.Table.from_pylist(self.episodes))
            atomic_write_json(self.root / STATS_PATH, _stats_to_json(aggregate_stats(self.episode_stats)))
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
        atomic_write_json(self.root / INFO_PATH, self.info)


# ------------------------------------------------------------------------------------------------ reader
@dataclass(frozen=True)
class VideoSlice:
    """Where an episode's frames of one camera live: a file and the time window inside it."""

    path: Path
    from_timestamp: float
    to_timestamp: float


@dataclass(frozen=True)
class Episode:
    """One robot's episode, numeric data in memory."""

    index: int
    task: str
    timestamps: np.ndarray  # (T,) float64 seconds from the episode start
    state: np.ndarray  # (T, state_dim) float32
    action: np.ndarray  # (T, action_dim) float32
    videos: dict[str, VideoSlice]  # camera name -> slice

    @property
    def length(self) -> int:
        return len(self.timestamps)


class LeRobotV3Dataset:
    """Reads a LeRobot v3.0 dataset: metadata and all numeric columns in memory, frames from mp4 on demand.

    Construction checks what can be checked without decoding video (use :func:`check_video_streams` for
    that) and raises :class:`DataError` naming the file and field of the first problem found.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        check_videos: bool = True,
        allow_empty: bool = False,
        state_key: str = STATE_KEY,
        action_key: str = ACTION_KEY,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(self.root, None, "dataset directory is missing")
        self.state_key, self.action_key = state_key, action_key
        self.info = read_json(self.root / INFO_PATH, "info")
        self._check_info()
        self.fps = int(self.info["fps"])
        feats = self.info["features"]
        self.cameras = {
            k[len(IMAGE_PREFIX) :]: (int(v["shape"][0]), int(v["shape"][1]))
            for k, v in feats.items()
            if v.get("dtype") == "video"
        }
        self.state_names = list(feats[state_key].get("names") or [])
        self.action_names = list(feats[action_key].get("names") or [])
        self.allow_empty = allow_empty
        if allow_empty and not (self.root / TASKS_PATH).exists():
            self.tasks: list[str] = []
            self.episodes_table = pa.table({c: pa.array([], pa.int64()) for c in ("episode_index",)})
            self._episodes: list[Episode] = []
            return
        tasks = read_parquet(self.root / TASKS_PATH, "tasks")
        if "task" not in tasks.column_names or "task_index" not in tasks.column_names:
            raise DataError(self.root / TASKS_PATH, "task", "needs columns 'task' and 'task_index'")
        order = np.argsort(tasks.column("task_index").to_numpy())
        self.tasks = [tasks.column("task").to_pylist()[i] for i in order]
        self.episodes_table = self._read_episodes()
        self._episodes = self._read_data()
        if check_videos:
            for ep in self._episodes:
                for cam, sl in ep.videos.items():
                    if not sl.path.is_file():
                        raise DataError(sl.path, camera_key(cam), f"camera stream of episode {ep.index} is missing")

    # -- metadata
    def _check_info(self) -> None:
        path = self.root / INFO_PATH
        info = self.info
        for key in ("codebase_version", "fps", "features", "data_path", "total_episodes", "total_frames"):
            if key not in info:
                raise DataError(path, key, "required field is missing")
        if info["codebase_version"] != CODEBASE_VERSION:
            raise DataError(
                path,
                "codebase_version",
                f"is '{info['codebase_version']}', only '{CODEBASE_VERSION}'"
                " is supported (convert with LeRobot's v2.1 -> v3.0 script)",
            )
        for key in (self.state_key, self.action_key):
            if key not in info["features"]:
                raise DataError(path, f"features.{key}", "feature is missing")
        if info.get("video_path") is None and any(v.get("dtype") == "video" for v in info["features"].values()):
            raise DataError(path, "video_path", "video features exist but no video_path template")

    def _read_episodes(self) -> pa.Table:
        ep_dir = self.root / "meta" / "episodes"
        files = sorted(ep_dir.glob("chunk-*/file-*.parquet"))
        if not files and self.allow_empty:
            return pa.table({"episode_index": pa.array([], pa.int64())})
        if not files:
            raise DataError(ep_dir, "episodes", "no episodes table; the dataset has no saved episode")
        table = pa.concat_tables([read_parquet(f, "episodes") for f in files], promote_options="permissive")
        for col in _EPISODE_COLUMNS:
            if col not in table.column_names:
                raise DataError(files[0], col, "episodes table column is missing")
        table = table.sort_by("episode_index")
        idx = table.column("episode_index").to_numpy()
        if not np.array_equal(idx, np.arange(len(idx))):
            raise DataError(files[0], "episode_index", "episodes must be numbered 0..N-1 without gaps")
        return table

    def _read_data(self) -> list[Episode]:
        rows = self.episodes_table.to_pylist()
        files: dict[tuple[int, int], pa.Table] = {}
        episodes = []
        for row in rows:
            key = (row["data/chunk_index"], row["data/file_index"])
            path = self.root / self.info["data_path"].format(chunk_index=key[0], file_index=key[1])
            if key not in files:
                table = read_parquet(path, "data")
                for col in ("index", "episode_index", "frame_index", "timestamp", self.state_key, self.action_key):
                    if col not in table.column_names:
                        raise DataError(path, col, "data column is missing")
                table = table.sort_by([("episode_index", "ascending"), ("frame_index", "ascending")])
                files[key] = (table, table.column("episode_index").to_numpy())
            table, ep_col = files[key]
            ep = row["episode_index"]
            lo, hi = np.searchsorted(ep_col, ep, side="left"), np.searchsorted(ep_col, ep, side="right")
            sel = table.slice(int(lo), int(hi - lo))
            length = sel.num_rows
            if length == 0:
                raise DataError(path, "episode_index", f"episode {ep} has no frames (empty episode)")
            if length != row["length"]:
                raise DataError(
                    path, "length", f"episode {ep} has {length} rows but the episodes table says {row['length']}"
                )
            ts = sel.column("timestamp").to_numpy().astype(np.float64)
            if np.any(np.diff(ts) <= 0):
                bad = int(np.argmax(np.diff(ts) <= 0)) + 1
                raise DataError(path, "timestamp", f"episode {ep}: timestamps not increasing at frame {bad}")
            state = _matrix(sel, self.state_key, path, ep)
            action = _matrix(sel, self.action_key, path, ep)
            videos = {}
            for cam in self.cameras:
                ck = camera_key(cam)
                try:
                    vpath = self.root / self.info["video_path"].format(
                        video_key=ck,
                        chunk_index=row[f"videos/{ck}/chunk_index"],
                        file_index=row[f"videos/{ck}/file_index"],
                    )
                    videos[cam] = VideoSlice(
                        vpath, float(row[f"videos/{ck}/from_timestamp"]), float(row[f"videos/{ck}/to_timestamp"])
                    )
                except KeyError as e:
                    raise DataError(
                        self.root / EPISODES_PATH.format(chunk_index=0, file_index=0),
                        str(e.args[0]),
                        f"episode {ep}: video location column is missing",
                    ) from None
            task_idx = int(sel.column("task_index")[0].as_py()) if "task_index" in sel.column_names else 0
            task = self.tasks[task_idx] if task_idx < len(self.tasks) else (row["tasks"] or [""])[0]
            episodes.append(Episode(ep, task, ts, state, action, videos))
        return episodes

    # -- access
    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return sum(e.length for e in self._episodes)

    def episode(self, i: int) -> Episode:
        return self._episodes[i]

    def __iter__(self) -> Iterable[Episode]:
        return iter(self._episodes)

    def episode_stats(self, i: int) -> dict[str, dict[str, np.ndarray]]:
        row = self.episodes_table.slice(i, 1).to_pylist()[0]
        stats: dict[str, dict[str, np.ndarray]] = {}
        for col, value in row.items():
            if col.startswith("stats/"):
                key, stat = col[len("stats/") :].rsplit("/", 1)
                stats.setdefault(key, {})[stat] = np.asarray(value)
        return stats


def _matrix(table: pa.Table, key: str, path: Path, ep: int) -> np.ndarray:
    col = table.column(key).combine_chunks()
    if not (pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type)):
        raise DataError(path, key, f"episode {ep}: expected a list column of floats, got {col.type}")
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    if len(lengths) and (lengths.min() != lengths.max()):
        raise DataError(path, key, f"episode {ep}: vectors of different lengths ({lengths.min()}..{lengths.max()})")
    try:
        arr = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), -1)
    except (ValueError, TypeError, pa.ArrowException) as e:
        raise DataError(path, key, f"episode {ep}: not a numeric vector column ({e})") from None
    if not np.isfinite(arr).all():
        frame = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise DataError(path, key, f"episode {ep}: NaN or inf at frame {frame}")
    return arr
