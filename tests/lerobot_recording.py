"""Recordings in exactly the layout LeRobot 0.4.4's own writer produces, written independently of CHORUS.

What LeRobot's ``LeRobotDataset.create / add_frame / save_episode / finalize`` writes, as observed on its
output (docs/data.md, "Checked against LeRobot"), and reproduced here where a reader can tell:

- ``meta/tasks.parquet``: a pandas DataFrame of ``task_index`` indexed by the unnamed task strings, so
  the strings are stored in a column ``__index_level_0__`` (written here with pandas itself, as LeRobot does);
- ``data/chunk-000/file-000.parquet``: every episode in one file, state and action as fixed-size float32
  lists, ``timestamp`` float32, and the ``huggingface`` schema metadata of ``datasets`` 4 (``"_type": "List"``);
- ``videos/<key>/chunk-000/file-000.mp4``: one AV1 stream per camera holding every episode back to back
  (SVT-AV1, keyframe every 2 frames), located per episode by ``from_timestamp``/``to_timestamp``;
- ``meta/episodes/chunk-000/file-000.parquet``: LeRobot's per-episode columns, its ``stats/<key>/<stat>``
  columns and ``meta/episodes/chunk_index|file_index``; ``meta/stats.json`` with its ten stat names;
- ``meta/info.json`` with LeRobot 0.4.4's keys in its order (``video_files_size_in_mb`` 200).

``tests/test_lerobot_import.py`` checks, when LeRobot is importable, that LeRobot's writer produces
the same schema as this one.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only, not its banner for every stream

STATS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


@dataclass
class Recording:
    """What was written, to compare a reader's view against."""

    root: Path
    fps: int
    states: list[np.ndarray]  # per episode (T, state_dim) float32
    actions: list[np.ndarray]  # per episode (T, action_dim) float32
    tasks: list[str]  # per episode
    cameras: dict[str, tuple[int, int]] = field(default_factory=dict)

    def frame_value(self, episode: int, frame: int) -> int:
        """The grey level of every pixel of every camera at this frame (see :func:`frame_level`)."""
        return frame_level(episode, frame)


def frame_level(episode: int, frame: int) -> int:
    """Grey levels far apart from frame to frame, so a decoder that returns the wrong frame is caught."""
    return (40 * episode + 23 * frame) % 200 + 20


def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-episode stats over axis 0: min/max keep an integer column's type, the rest are floats."""
    raw = np.asarray(x)
    x = raw.astype(np.float64)
    lo, hi = (raw.min(0), raw.max(0)) if raw.dtype.kind in "iu" else (x.min(0), x.max(0))
    out = {"min": lo, "max": hi, "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    qs = np.quantile(x, list(QUANTILES.values()), axis=0)
    out.update({k: qs[i] for i, k in enumerate(QUANTILES)})
    return out


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    px = frames.reshape(-1, 3).astype(np.float64) / 255.0
    st = _stats(px)
    return {k: np.array([len(frames)]) if k == "count" else v.reshape(3, 1, 1) for k, v in st.items()}


def _encode(path: Path, frames: np.ndarray, fps: int) -> None:
    """Every episode's frames (N, H, W, 3) into one AV1 mp4, as LeRobot's encoder + concatenation leave it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream("libsvtav1", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        stream.options = {"g": "2", "crf": "30"}
        for i, img in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, fps)
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_lerobot_recording(
    root: Path,
    *,
    fps: int,
    state_dim: int,
    action_dim: int,
    lengths: tuple[int, ...] = (20, 25, 22),
    cameras: dict[str, tuple[int, int]] | None = None,
    task: str | list[str] = "lift the basket",
    robot_type: str = "so100",
    seed: int = 0,
) -> Recording:
    """One robot's recording as LeRobot 0.4.4 writes it (every episode in one data file and one video file
    per camera). ``task`` may give one task per episode."""
    cameras = {"top": (64, 64), "wrist": (64, 64)} if cameras is None else cameras
    tasks = [task] * len(lengths) if isinstance(task, str) else list(task)
    rng = np.random.default_rng(seed)
    states = [rng.normal(size=(n, state_dim)).astype(np.float32) for n in lengths]
    actions = [rng.normal(size=(n, action_dim)).astype(np.float32) for n in lengths]
    unique_tasks = list(dict.fromkeys(tasks))

    features: dict = {
        "observation.state": {"dtype": "float32", "shape": [state_dim], "names": [f"s{i}" for i in range(state_dim)]},
        "action": {"dtype": "float32", "shape": [action_dim], "names": [f"a{i}" for i in range(action_dim)]},
    }
    for cam, (h, w) in cameras.items():
        features[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "av1",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    features.update(INDEX_FEATURES)

    # -- data: one file, every episode
    ep_idx = np.concatenate([np.full(n, e) for e, n in enumerate(lengths)]).astype(np.int64)
    frame_idx = np.concatenate([np.arange(n) for n in lengths]).astype(np.int64)
    task_idx = np.concatenate([np.full(n, unique_tasks.index(t)) for n, t in zip(lengths, tasks, strict=True)])
    ts = (frame_idx / fps).astype(np.float32)

    def fixed(x: np.ndarray) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), pa.float32()), x.shape[1])

    data = pa.table(
        {
            "observation.state": fixed(np.concatenate(states)),
            "action": fixed(np.concatenate(actions)),
            "timestamp": pa.array(ts, pa.float32()),
            "frame_index": pa.array(frame_idx),
            "episode_index": pa.array(ep_idx),
            "index": pa.array(np.arange(len(ep_idx), dtype=np.int64)),
            "task_index": pa.array(task_idx.astype(np.int64)),
        }
    )
    hf = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        value = {"dtype": ft["dtype"], "_type": "Value"}
        hf[key] = value if key in INDEX_FEATURES else {"feature": value, "length": ft["shape"][0], "_type": "List"}
    data = data.replace_schema_metadata(
        {b"huggingface": json.dumps({"info": {"features": hf}, "fingerprint": f"{seed:016x}"}).encode()}
    )
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(data, root / "data" / "chunk-000" / "file-000.parquet")

    # -- videos: one file per camera, every episode
    all_frames = {}
    for cam, (h, w) in cameras.items():
        levels = [frame_level(e, k) for e, n in enumerate(lengths) for k in range(n)]
        frames = np.stack([np.full((h, w, 3), v, np.uint8) for v in levels])
        all_frames[cam] = frames
        _encode(root / "videos" / f"observation.images.{cam}" / "chunk-000" / "file-000.mp4", frames, fps)

    # -- episodes table, with per-episode stats
    rows, per_episode = [], []
    start, t0 = 0, 0.0
    for e, n in enumerate(lengths):
        row: dict = {
            "episode_index": e,
            "tasks": [tasks[e]],
            "length": n,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": start,
            "dataset_to_index": start + n,
        }
        for cam in cameras:
            key = f"videos/observation.images.{cam}"
            row |= {f"{key}/chunk_index": 0, f"{key}/file_index": 0}
            row |= {f"{key}/from_timestamp": t0, f"{key}/to_timestamp": t0 + n / fps}
        sl = slice(start, start + n)
        st = {"observation.state": _stats(states[e]), "action": _stats(actions[e])}
        st |= {f"observation.images.{c}": _image_stats(f[sl]) for c, f in all_frames.items()}
        for col, x in (("timestamp", ts), ("frame_index", frame_idx), ("episode_index", ep_idx), ("index", None)):
            st[col] = _stats((np.arange(len(ep_idx)) if x is None else x)[sl].reshape(-1, 1))
        st["task_index"] = _stats(task_idx[sl].reshape(-1, 1))
        per_episode.append(st)
        for key, d in st.items():
            for s in STATS:
                row[f"stats/{key}/{s}"] = np.asarray(d[s]).tolist()
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        rows.append(row)
        start, t0 = start + n, t0 + n / fps
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")

    # -- tasks: pandas, unnamed index of task strings (LeRobot's write_tasks)
    pd.DataFrame({"task_index": range(len(unique_tasks))}, index=unique_tasks).to_parquet(
        root / "meta" / "tasks.parquet"
    )

    # -- global stats and info
    counts = np.array(lengths, np.float64)
    stats_json = {}
    for key in per_episode[0]:
        w = counts / counts.sum()
        means = np.stack([p[key]["mean"] for p in per_episode])
        shape = (-1,) + (1,) * (means.ndim - 1)
        mean = (w.reshape(shape) * means).sum(0)
        var = (w.reshape(shape) * (np.stack([p[key]["std"] for p in per_episode]) ** 2 + (means - mean) ** 2)).sum(0)
        agg = {
            "min": np.stack([p[key]["min"] for p in per_episode]).min(0),
            "max": np.stack([p[key]["max"] for p in per_episode]).max(0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([int(counts.sum())]),
        }
        agg |= {q: (w.reshape(shape) * np.stack([p[key][q] for p in per_episode])).sum(0) for q in QUANTILES}
        stats_json[key] = {s: np.asarray(v).tolist() for s, v in agg.items()}
    (root / "meta" / "stats.json").write_text(json.dumps(stats_json, indent=4))
    info = {
        "codebase_version": "v3.0",
        "robot_type": robot_type,
        "total_episodes": len(lengths),
        "total_frames": int(sum(lengths)),
        "total_tasks": len(unique_tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return Recording(root, fps, states, actions, tasks, dict(cameras))


def schema_of(root: Path) -> dict:
    """What a reader can tell of a recording's layout, values aside: files, info keys and features,
    parquet columns and types, schema metadata keys, pandas index columns, video codec and layout."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    out: dict = {
        "files": sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()),
        "info_keys": list(info),
        "info": {k: v for k, v in info.items() if k not in ("robot_type", "total_episodes", "total_frames")},
    }
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet"):
        schema = pq.read_schema(root / rel)
        meta = schema.metadata or {}
        out[rel] = {
            "columns": [(f.name, str(f.type)) for f in schema],
            "metadata": sorted(meta),
            "pandas_index": json.loads(meta[b"pandas"])["index_columns"] if b"pandas" in meta else None,
            "hf_features": json.loads(meta[b"huggingface"])["info"]["features"] if b"huggingface" in meta else None,
        }
    for cam in sorted(k for k, v in info["features"].items() if v["dtype"] == "video"):
        with av.open(str(root / "videos" / cam / "chunk-000" / "file-000.mp4")) as c:
            frames = [(f.key_frame) for f in c.decode(video=0)]
            out[cam] = {"codec": c.streams.video[0].codec_context.name, "keyframe_every": frames.index(True, 1)}
    stats = json.loads((root / "meta" / "stats.json").read_text())
    out["stats"] = {k: sorted(v) for k, v in stats.items()}
    return out
