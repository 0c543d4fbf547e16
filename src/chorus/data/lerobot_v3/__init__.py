"""LeRobot v3.0 datasets on disk: a crash-safe episode writer and a pyarrow + PyAV reader.

Layout (exactly LeRobot's published v3.0 format, so ``LeRobotDataset`` loads what we write)::

    meta/info.json                               codebase_version "v3.0", fps, features, path templates, totals
    meta/stats.json                              per-feature mean/std/min/max/count/q01/q10/q50/q90/q99
    meta/tasks.parquet                           task strings (pandas index, unnamed as LeRobot writes it) -> task_index
    meta/episodes/chunk-000/file-000.parquet     one row per episode: lengths, file locations, per-episode stats
    data/chunk-XXX/file-YYY.parquet              index, episode_index, frame_index, timestamp, task_index, state, action
    videos/<camera key>/chunk-XXX/file-YYY.mp4   one stream per camera

The writer puts each episode in its own data and video files (file index = episode index within a
chunk of ``chunks_size`` files). Every file is written to a temporary name and renamed into place;
the episodes table is rewritten last, so a crash at any point loses at most the episode in flight.
The reader accepts LeRobot's other legal arrangement too (several episodes per file).
"""

from chorus.data.lerobot_v3.layout import (
    ACTION_KEY,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    ENV_STATE_KEY,
    EPISODES_PATH,
    IMAGE_PREFIX,
    INFO_PATH,
    STAGING_DIR,
    STATE_KEY,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
    atomic_write_json,
    camera_key,
    make_features,
    read_json,
)
from chorus.data.lerobot_v3.reader import Episode, LeRobotV3Dataset, VideoSlice
from chorus.data.lerobot_v3.writer import EpisodeBuffer, LeRobotV3Writer

__all__ = [
    "ACTION_KEY",
    "CHUNKS_SIZE",
    "CODEBASE_VERSION",
    "DATA_PATH",
    "ENV_STATE_KEY",
    "EPISODES_PATH",
    "IMAGE_PREFIX",
    "INFO_PATH",
    "STAGING_DIR",
    "STATE_KEY",
    "STATS_PATH",
    "TASKS_PATH",
    "VIDEO_PATH",
    "Episode",
    "EpisodeBuffer",
    "LeRobotV3Dataset",
    "LeRobotV3Writer",
    "VideoSlice",
    "atomic_write_json",
    "camera_key",
    "make_features",
    "read_json",
]
