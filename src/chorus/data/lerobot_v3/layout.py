"""LeRobot v3.0 layout: paths, feature specs, per-episode stats, and atomic file writes."""

from __future__ import annotations

import errno
import json
import os
import stat
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from chorus.data.video import DEFAULT_CODEC, codec_label
from chorus.errors import DataError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200  # LeRobot 0.4.4's default
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
STAGING_DIR = ".staging"  # temporary files of the episode in flight; removed on the next open

STATE_KEY = "observation.state"
ACTION_KEY = "action"
#: LeRobot's key for privileged simulator state (as its simulation datasets use it): here, per frame, where
#: the robot's hand has to go, in the frame its end-effector actions use. Training may read it out of the
#: image tokens (``--look-weight``); a policy never receives it.
ENV_STATE_KEY = "observation.environment_state"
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


def why_unreadable(path: Path, kind: str = "file") -> str | None:
    """Why ``path`` cannot be read as a ``kind`` ("file" or "directory"), or None when it can: missing,
    a symlink loop or a broken symlink, the wrong kind of thing, or no permission."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return f"{kind} is missing" + (" (a broken symlink)" if path.is_symlink() else "")
    except PermissionError:
        return f"{kind} cannot be reached (permission denied)"
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "is a symlink loop"
        return f"{kind} cannot be reached ({e.strerror or e})"
    want_dir = kind == "directory"
    if stat.S_ISDIR(st.st_mode) != want_dir:
        return f"is not a {kind}"
    if not os.access(path, os.R_OK | (os.X_OK if want_dir else 0)):
        return f"{kind} is not readable (permission denied)"
    return None


def read_json(path: Path, what: str) -> Any:
    if (why := why_unreadable(path)) is not None:
        raise DataError(path, what, why)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(path, what, f"is not valid JSON ({e})") from None
    except OSError as e:
        raise DataError(path, what, f"cannot be read ({e.strerror or e})") from None


def read_parquet(path: Path, what: str) -> pa.Table:
    if (why := why_unreadable(path)) is not None:
        raise DataError(path, what, why.replace("file", "parquet file", 1))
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
    env_state_names: list[str] | None = None,
) -> dict[str, dict[str, Any]]:
    """LeRobot feature specs for one robot: state, action, optionally the environment state, one video per
    camera, and the index columns."""
    feats: dict[str, dict[str, Any]] = {
        ACTION_KEY: {"dtype": "float32", "shape": [len(action_names)], "names": list(action_names)},
        STATE_KEY: {"dtype": "float32", "shape": [len(state_names)], "names": list(state_names)},
    }
    if env_state_names:
        feats[ENV_STATE_KEY] = {"dtype": "float32", "shape": [len(env_state_names)], "names": list(env_state_names)}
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
    """LeRobot's per-feature stats over axis 0 (x: (N, D)); min and max keep an integer column's type."""
    raw, x = x, x.astype(np.float64)
    lo, hi = (raw.min(0), raw.max(0)) if raw.dtype.kind in "iu" else (x.min(0), x.max(0))
    out = {"min": lo, "max": hi, "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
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
    """tasks.parquet as LeRobot writes it: a pandas DataFrame of ``task_index`` indexed by the (unnamed)
    task strings, which pandas stores in a column ``__index_level_0__`` and names in its metadata."""
    index = "__index_level_0__"
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), index: pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": [index],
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
            {"name": None, "field_name": index, "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _hf_features(features: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The ``huggingface`` schema metadata that ``datasets`` 4 writes (LeRobot 0.4 needs datasets >= 4), so
    HF/LeRobot loaders see the same types."""
    out: dict[str, Any] = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        value = {"dtype": ft["dtype"], "_type": "Value"}
        out[key] = value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}
    return {"info": {"features": out}}


def _chunk_file(episode_index: int) -> tuple[int, int]:
    return divmod(episode_index, CHUNKS_SIZE)
