"""Reader for LeRobot v3.0 datasets: metadata and numeric columns in memory, frames from mp4 on demand."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from chorus.data.lerobot_v3.layout import (
    _EPISODE_COLUMNS,
    ACTION_KEY,
    CODEBASE_VERSION,
    ENV_STATE_KEY,
    EPISODES_PATH,
    IMAGE_PREFIX,
    INFO_PATH,
    STATE_KEY,
    TASKS_PATH,
    camera_key,
    read_json,
    read_parquet,
)
from chorus.errors import DataError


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
    env_state: np.ndarray | None = None  # (T, k) float32: observation.environment_state, where recorded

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
        #: names of observation.environment_state's entries ([] when the dataset has none)
        self.env_state_names = list(feats[ENV_STATE_KEY].get("names") or []) if ENV_STATE_KEY in feats else []
        self.allow_empty = allow_empty
        if allow_empty and not (self.root / TASKS_PATH).exists():
            self.tasks: list[str] = []
            self.episodes_table = pa.table({c: pa.array([], pa.int64()) for c in ("episode_index",)})
            self._episodes: list[Episode] = []
            return
        self.tasks = read_tasks(self.root / TASKS_PATH)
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
        optional = [ENV_STATE_KEY] if ENV_STATE_KEY in info["features"] else []
        for key in (self.state_key, self.action_key, *optional):
            if key not in info["features"]:
                raise DataError(path, f"features.{key}", "feature is missing")
            shape = info["features"][key].get("shape")
            if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) and shape[0] > 0):
                raise DataError(path, f"features.{key}.shape", f"must be [n] with n > 0, got {shape!r:.60}")
        if info.get("video_path") is None and any(v.get("dtype") == "video" for v in info["features"].values()):
            raise DataError(path, "video_path", "video features exist but no video_path template")

    def _read_episodes(self) -> pa.Table:
        ep_dir = self.root / "meta" / "episodes"
        files = sorted(ep_dir.glob("chunk-*/file-*.parquet"))
        if not files and self.allow_empty:
            return pa.table({"episode_index": pa.array([], pa.int64())})
        if not files:
            raise DataError(ep_dir, "episodes", "no episodes table; the dataset has no saved episode")
        self._episode_files = files
        table = pa.concat_tables([read_parquet(f, "episodes") for f in files], promote_options="permissive")
        for col in _EPISODE_COLUMNS:
            if col not in table.column_names:
                raise DataError(files[0], col, "episodes table column is missing")
        table = table.sort_by("episode_index")
        idx = table.column("episode_index").to_numpy()
        if not np.array_equal(idx, np.arange(len(idx))):
            raise DataError(files[0], "episode_index", "episodes must be numbered 0..N-1 without gaps")
        return table

    def _episodes_file(self, row: dict) -> Path:
        """The episodes-table file that holds ``row`` (LeRobot records it; else the first file)."""
        chunk, file = row.get("meta/episodes/chunk_index"), row.get("meta/episodes/file_index")
        if chunk is not None and file is not None:
            return self.root / EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        return self._episode_files[0]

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
            table_path = self._episodes_file(row)
            if length != row["length"]:
                raise DataError(
                    table_path,
                    "length",
                    f"says episode {ep} has {row['length']} frames, but {path.name} holds {length} rows of it",
                )
            lo_idx, hi_idx = row["dataset_from_index"], row["dataset_to_index"]
            if hi_idx - lo_idx != length:
                raise DataError(
                    table_path,
                    "dataset_to_index",
                    f"episode {ep}: rows {lo_idx}..{hi_idx} do not span its {length} frames",
                )
            frame_idx = sel.column("frame_index").to_numpy()
            if not np.array_equal(frame_idx, np.arange(length)):
                bad = int(np.argmax(frame_idx != np.arange(length)))
                raise DataError(
                    path,
                    "frame_index",
                    f"episode {ep}: frames must be numbered 0..{length - 1}; frame {bad} is numbered {frame_idx[bad]}",
                )
            global_idx = sel.column("index").to_numpy()
            if not np.array_equal(np.diff(global_idx), np.ones(length - 1, np.int64)):
                raise DataError(path, "index", f"episode {ep}: the global index must count up by one frame by frame")
            if global_idx[0] != lo_idx:  # the data numbers its rows consistently: the table is what disagrees
                raise DataError(
                    table_path,
                    "dataset_from_index",
                    f"episode {ep}: the episodes table says rows {lo_idx}..{hi_idx - 1}, "
                    f"{path.name} numbers them {global_idx[0]}..{global_idx[-1]}",
                )
            ts = sel.column("timestamp").to_numpy().astype(np.float64)
            if np.any(np.diff(ts) <= 0):
                bad = int(np.argmax(np.diff(ts) <= 0)) + 1
                raise DataError(path, "timestamp", f"episode {ep}: timestamps not increasing at frame {bad}")
            feats = self.info["features"]
            state = _matrix(sel, self.state_key, path, ep, width=feats[self.state_key]["shape"][0])
            action = _matrix(sel, self.action_key, path, ep, width=feats[self.action_key]["shape"][0])
            env = None
            if ENV_STATE_KEY in feats:
                if ENV_STATE_KEY not in sel.column_names:
                    raise DataError(path, ENV_STATE_KEY, "data column is missing (info.json declares it)")
                env = _matrix(sel, ENV_STATE_KEY, path, ep, width=feats[ENV_STATE_KEY]["shape"][0])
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
            episodes.append(Episode(ep, task, ts, state, action, videos, env))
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


def read_tasks(path: Path) -> list[str]:
    """tasks.parquet -> task strings in task_index order, however pandas stored the task strings.

    LeRobot writes a DataFrame of ``task_index`` indexed by the task strings. pandas keeps that index as
    a column named after it (``task``) or, when unnamed, ``__index_level_0__`` (LeRobot's writer, its
    aggregation tools and its v2.1 -> v3.0 converter); a DataFrame with a plain RangeIndex keeps the
    strings in an ordinary ``task`` column. The pandas schema metadata says which column holds them.
    """
    table = read_parquet(path, "tasks")
    names = table.column_names
    if "task_index" not in names:
        raise DataError(path, "task_index", f"tasks table column is missing (columns: {names})")
    candidates = ["task"]
    meta = (table.schema.metadata or {}).get(b"pandas")
    if meta is not None:
        try:
            index_columns = json.loads(meta).get("index_columns", [])
        except (ValueError, AttributeError):
            raise DataError(path, "pandas", "schema metadata is not valid JSON") from None
        # A stored index is a column name; a RangeIndex is a {"kind": "range", ...} descriptor (no column).
        candidates = [c for c in index_columns if isinstance(c, str)] + candidates
    column = next((c for c in candidates if c in names and c != "task_index"), None)
    if column is None:
        raise DataError(path, "task", f"no column holds the task strings (columns: {names})")
    tasks, index = table.column(column), table.column("task_index")
    if not (pa.types.is_string(tasks.type) or pa.types.is_large_string(tasks.type)):
        raise DataError(path, column, f"task strings must be text, got {tasks.type}")
    if not pa.types.is_integer(index.type):
        raise DataError(path, "task_index", f"must be integers, got {index.type}")
    idx = index.to_numpy(zero_copy_only=False)
    if not np.array_equal(np.sort(idx), np.arange(len(idx))):
        raise DataError(path, "task_index", f"must number the tasks 0..{len(idx) - 1}, got {sorted(idx.tolist())}")
    texts = tasks.to_pylist()
    if any(t is None for t in texts):
        raise DataError(path, column, "a task string is missing (null)")
    return [texts[i] for i in np.argsort(idx)]


def _matrix(table: pa.Table, key: str, path: Path, ep: int, *, width: int) -> np.ndarray:
    """A vector column of one episode as (T, width) float32; ``width`` is what info.json declares."""
    col = table.column(key).combine_chunks()
    if not (pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type)):
        raise DataError(path, key, f"episode {ep}: expected a list column of floats, got {col.type}")
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    if len(lengths) and (lengths.min() != lengths.max()):
        raise DataError(path, key, f"episode {ep}: vectors of different lengths ({lengths.min()}..{lengths.max()})")
    if len(lengths) and lengths[0] != width:
        raise DataError(path, key, f"episode {ep}: vectors of {lengths[0]} values, but info.json says {width}")
    try:
        arr = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), -1)
    except (ValueError, TypeError, pa.ArrowException) as e:
        raise DataError(path, key, f"episode {ep}: not a numeric vector column ({e})") from None
    if not np.isfinite(arr).all():
        frame = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise DataError(path, key, f"episode {ep}: NaN or inf at frame {frame}")
    return arr
