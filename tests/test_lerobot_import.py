"""Recordings in LeRobot's own layout (tests/lerobot_recording.py, and LeRobot itself when installed)
import as they are: every way pandas stores the tasks table, AV1 video, several episodes per file."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from chorus.data.lerobot_v3 import LeRobotV3Dataset
from chorus.data.lerobot_v3.reader import read_tasks
from chorus.data.team import TeamDataset
from chorus.data.tuples import decode_episode_frames
from chorus.errors import DataError
from tests.helpers import run
from tests.lerobot_recording import frame_level, schema_of, write_lerobot_recording


def test_the_reader_reads_lerobot_layout_value_for_value_and_frame_for_frame(tmp_path: Path) -> None:
    rec = write_lerobot_recording(tmp_path / "so100", fps=10, state_dim=7, action_dim=6, lengths=(5, 8, 6),
                                  cameras={"top": (32, 48)}, task=["lift", "lift", "push"])  # fmt: skip
    assert pq.read_schema(tmp_path / "so100/meta/tasks.parquet").names == ["task_index", "__index_level_0__"]
    ds = LeRobotV3Dataset(rec.root)
    assert (ds.num_episodes, ds.num_frames, ds.fps) == (3, 19, 10)
    assert ds.tasks == ["lift", "push"]
    for e in range(3):
        ep = ds.episode(e)
        assert ep.task == rec.tasks[e]
        np.testing.assert_array_equal(ep.state, rec.states[e])
        np.testing.assert_array_equal(ep.action, rec.actions[e])
        assert ep.videos["top"].path.name == "file-000.mp4"  # all episodes share one AV1 file
        frames = decode_episode_frames(ep, "top")
        assert frames.shape == (ep.length, 32, 48, 3)
        want = np.array([frame_level(e, k) for k in range(ep.length)])
        assert np.abs(frames.reshape(ep.length, -1).mean(1) - want).max() < 3  # the right frame, not a neighbour


def _tasks_file(path: Path, layout: str) -> None:
    tasks = ["pick", "place"]
    if layout == "lerobot (unnamed index)":
        pd.DataFrame({"task_index": [0, 1]}, index=tasks).to_parquet(path)
    elif layout == "named index":
        pd.DataFrame({"task_index": [0, 1]}, index=pd.Index(tasks, name="task")).to_parquet(path)
    elif layout == "range index":
        pd.DataFrame({"task": tasks, "task_index": [0, 1]}).to_parquet(path)
    elif layout == "no pandas metadata":
        pq.write_table(pa.table({"task_index": [1, 0], "task": tasks[::-1]}), path)
    elif layout == "large strings":
        pq.write_table(pa.table({"task_index": [0, 1], "task": pa.array(tasks, pa.large_string())}), path)


@pytest.mark.parametrize(
    "layout", ["lerobot (unnamed index)", "named index", "range index", "no pandas metadata", "large strings"]
)
def test_tasks_table_in_every_layout_pandas_and_lerobot_write(tmp_path: Path, layout: str) -> None:
    _tasks_file(tmp_path / "tasks.parquet", layout)
    assert read_tasks(tmp_path / "tasks.parquet") == ["pick", "place"]


@pytest.mark.parametrize(
    ("table", "match"),
    [
        (pa.table({"task": ["a"]}), "task_index: tasks table column is missing"),
        (pa.table({"task_index": [0], "name": ["a"]}), "no column holds the task strings"),
        (pa.table({"task_index": [0], "task": [3]}), "task strings must be text"),
        (pa.table({"task_index": [0, 0], "task": ["a", "b"]}), r"must number the tasks 0..1"),
        (pa.table({"task_index": [0], "task": pa.array([None], pa.string())}), "null"),
    ],
)
def test_a_bad_tasks_table_is_one_located_error(tmp_path: Path, table: pa.Table, match: str) -> None:
    pq.write_table(table, tmp_path / "tasks.parquet")
    with pytest.raises(DataError, match=match):
        read_tasks(tmp_path / "tasks.parquet")


def _team_spec(tmp_path: Path, arx: Path, yam: Path) -> Path:
    spec = {
        "team": "lift",
        "task": "lift the basket",
        "robots": [
            {"name": "arx", "embodiment": "arx/arm", "role": "You hold the left handle.", "dataset": str(arx)},
            {"name": "yam", "embodiment": "yam/mobile", "role": "You hold the right handle.", "dataset": str(yam)},
        ],
        "start_times": [{"arx": 0.0, "yam": 0.1}, {"arx": 0.0, "yam": 0.0}],
    }
    path = tmp_path / "team.json"
    path.write_text(json.dumps(spec))
    return path


def test_a_team_of_two_lerobot_recordings_imports_validates_gets_stats_and_trains(tmp_path: Path, capsys) -> None:
    """7 dims at 10 fps and 10 dims at 30 fps, 64 px AV1 cameras, several episodes per file."""
    arx = write_lerobot_recording(tmp_path / "rec/arx", fps=10, state_dim=7, action_dim=7, lengths=(20, 24))
    yam = write_lerobot_recording(tmp_path / "rec/yam", fps=30, state_dim=10, action_dim=10, lengths=(60, 72), seed=1)
    team = tmp_path / "team"
    code, out, err = run(capsys, "data", "team-create", _team_spec(tmp_path, arx.root, yam.root), "--out", team)
    assert code == 0, err
    code, out, err = run(capsys, "data", "validate", team)
    assert code == 0, err
    assert "arx: 2 episodes / 44 frames at 10 Hz" in out and "yam: 2 episodes / 132 frames at 30 Hz" in out
    code, out, err = run(capsys, "data", "stats", team)
    assert code == 0, err
    stats = json.loads((team / "norm_stats.json").read_text())
    mean = np.asarray(stats["robots"]["yam"]["action"]["mean"])
    np.testing.assert_allclose(mean[:10], np.concatenate(yam.actions).mean(0), atol=1e-5)
    opened = TeamDataset(team)
    np.testing.assert_array_equal(opened.robot("arx").dataset.episode(1).action, arx.actions[1])
    code, out, err = run(capsys, "train", "debug", "--exp-name", "lerobot", "--runs-dir", tmp_path / "runs",
                         "--data.no-synthetic", "--data.path", team, "--num-steps", "2")  # fmt: skip
    assert code == 0, err
    rows = [json.loads(x) for x in (tmp_path / "runs/debug/lerobot/metrics.jsonl").read_text().splitlines()]
    losses = [r["train/loss"] for r in rows if "train/loss" in r]
    assert len(losses) == 2 and all(np.isfinite(losses))


# --------------------------------------------------------------------------- LeRobot itself, when installed
_RECORD_WITH_LEROBOT = r"""
import sys
from pathlib import Path
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

root, fps, dims = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
feats = {
    "observation.state": {"dtype": "float32", "shape": (dims,), "names": [f"s{i}" for i in range(dims)]},
    "action": {"dtype": "float32", "shape": (dims,), "names": [f"a{i}" for i in range(dims)]},
    "observation.images.top": {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
    "observation.images.wrist": {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
}
ds = LeRobotDataset.create(repo_id="local/rec", fps=fps, features=feats, root=root, robot_type="so100", use_videos=True)
rng = np.random.default_rng(0)
for n in (2 * fps, 2 * fps + 5, 2 * fps + 2):
    for t in range(n):
        img = np.full((64, 64, 3), (23 * t) % 200 + 20, np.uint8)
        ds.add_frame({"observation.state": rng.normal(size=dims).astype(np.float32),
                      "action": rng.normal(size=dims).astype(np.float32),
                      "observation.images.top": img, "observation.images.wrist": img, "task": "lift the basket"})
    ds.save_episode()
ds.finalize()
"""


@pytest.mark.slow
@pytest.mark.skipif(
    importlib.util.find_spec("lerobot") is None,
    reason="LeRobot is not installed here (it is never a dependency of CHORUS); run once in a scratch venv: "
    "pip install lerobot==0.4.4 -e . && pytest -m slow tests/test_lerobot_import.py (docs/data.md)",
)
def test_recordings_written_by_lerobot_itself_import_and_match_the_test_generator(tmp_path: Path, capsys) -> None:
    roots = {}
    for name, fps, dims in (("arx", 10, 7), ("yam", 30, 10)):
        roots[name] = tmp_path / "lerobot" / name
        subprocess.run([sys.executable, "-c", _RECORD_WITH_LEROBOT, roots[name], str(fps), str(dims)],
                       check=True, capture_output=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})  # fmt: skip
        ours = write_lerobot_recording(tmp_path / "ours" / name, fps=fps, state_dim=dims, action_dim=dims,
                                       lengths=(2 * fps, 2 * fps + 5, 2 * fps + 2))  # fmt: skip
        theirs_schema, ours_schema = schema_of(roots[name]), schema_of(ours.root)
        for key in theirs_schema:
            assert theirs_schema[key] == ours_schema[key], key
    team = tmp_path / "team"
    spec = _team_spec(tmp_path, roots["arx"], roots["yam"])
    obj = json.loads(spec.read_text())
    obj["start_times"] = [{"arx": 0.0, "yam": 0.0}] * 3
    spec.write_text(json.dumps(obj))
    assert run(capsys, "data", "team-create", spec, "--out", team)[0] == 0
    assert run(capsys, "data", "validate", team)[0] == 0
    assert run(capsys, "data", "stats", team)[0] == 0
    code, _, err = run(capsys, "train", "debug", "--exp-name", "lerobot", "--runs-dir", tmp_path / "runs",
                       "--data.no-synthetic", "--data.path", team, "--num-steps", "2")  # fmt: skip
    assert code == 0, err
    shutil.rmtree(tmp_path / "ours")
