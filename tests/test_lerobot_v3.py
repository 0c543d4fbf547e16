"""The writer produces LeRobot's v3.0 layout field by field, and survives crashes."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from chorus.data import lerobot_v3 as lr
from chorus.data.lerobot_v3 import LeRobotV3Dataset, LeRobotV3Writer
from chorus.data.video import VideoReader, decode_all
from chorus.errors import DataError
from tests.lerobot_recording import schema_of, write_lerobot_recording

CAMS = {"top": (16, 24), "wrist": (8, 8)}
STATS = ["count", "max", "mean", "min", "q01", "q10", "q50", "q90", "q99", "std"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """The layout LeRobot's own writer produces (tests/lerobot_recording.py, checked against LeRobot 0.4.4)."""
    root = tmp_path_factory.mktemp("reference") / "ds"
    write_lerobot_recording(root, fps=15, state_dim=2, action_dim=2, lengths=(12, 7), cameras=CAMS)
    return schema_of(root) | {"root": root}


def _frame(t: int, cams=CAMS) -> dict:
    return {c: np.full((h, w, 3), (10 * t) % 250, np.uint8) for c, (h, w) in cams.items()}


def _write(root: Path, lengths=(12, 7), tasks=("reach", "reach")) -> LeRobotV3Writer:
    w = LeRobotV3Writer.create(
        root, fps=15, state_names=["x", "y"], action_names=["x", "g"], cameras=CAMS, robot_type="toy/arm"
    )
    for n, task in zip(lengths, tasks, strict=True):
        ep = w.start_episode(task)
        for t in range(n):
            ep.add_frame(state=[t, -t], action=[t + 1, t % 2], images=_frame(t))
        w.save_episode(ep)
    return w


def test_info_json_matches_lerobots_layout(tmp_path, reference):
    _write(tmp_path / "ds")
    info = json.loads((tmp_path / "ds" / lr.INFO_PATH).read_text())
    assert list(info) == reference["info_keys"]
    ref = reference["info"]
    for key in ("codebase_version", "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path",
                "video_path"):  # fmt: skip
        assert info[key] == ref[key], key
    assert info["fps"] == 15
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 19, 1)
    assert info["splits"] == {"train": "0:2"}
    feats, ref_feats = info["features"], ref["features"]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[key] == ref_feats[key], key
    assert feats["observation.state"] == {"dtype": "float32", "shape": [2], "names": ["x", "y"]}
    assert feats["action"] == {"dtype": "float32", "shape": [2], "names": ["x", "g"]}
    top, ref_top = feats["observation.images.top"], ref_feats["observation.images.top"]
    assert {k: v for k, v in top.items() if k != "info"} == {k: v for k, v in ref_top.items() if k != "info"}
    assert list(top["info"]) == list(ref_top["info"])
    assert top["info"]["video.fps"] == 15
    assert top["info"]["video.codec"] == "h264"  # ours; LeRobot's default is AV1 and both are read


def test_parquet_tables_match_lerobots_layout(tmp_path, reference):
    root = tmp_path / "ds"
    _write(root, tasks=("reach", "push"))
    ours = schema_of(root)
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"):
        assert sorted(ours[rel]["columns"]) == sorted(reference[rel]["columns"]), rel
        assert ours[rel]["metadata"] == reference[rel]["metadata"], rel
    data_rel = "data/chunk-000/file-000.parquet"
    assert ours[data_rel]["hf_features"] == reference[data_rel]["hf_features"]
    tasks_rel = "meta/tasks.parquet"
    assert ours[tasks_rel]["pandas_index"] == reference[tasks_rel]["pandas_index"] == ["__index_level_0__"]
    assert ours["stats"] == reference["stats"]

    data = pq.read_table(root / lr.DATA_PATH.format(chunk_index=0, file_index=1))
    assert data.column("episode_index").to_pylist() == [1] * 7
    assert data.column("index").to_pylist() == list(range(12, 19))  # global index continues across episodes
    assert data.column("task_index").to_pylist() == [1] * 7
    assert np.allclose(data.column("timestamp").to_numpy(), np.arange(7) / 15)
    assert data.column("observation.state").to_pylist()[3] == [3.0, -3.0]
    eps = pq.read_table(root / lr.EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pylist()
    assert [e["length"] for e in eps] == [12, 7]
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, 12), (12, 19)]
    assert eps[1]["tasks"] == ["push"]
    assert eps[1]["videos/observation.images.top/to_timestamp"] == pytest.approx(7 / 15)

    # Read the way LeRobot reads it: pandas, task strings as the (unnamed) index, as in LeRobot's own files.
    tasks, ref_tasks = pd.read_parquet(root / lr.TASKS_PATH), pd.read_parquet(reference["root"] / lr.TASKS_PATH)
    assert tasks.index.name == ref_tasks.index.name
    assert tasks.loc["push"]["task_index"] == 1
    assert tasks.iloc[0].name == "reach"


def test_stats_json_has_every_lerobot_stat(tmp_path):
    _write(tmp_path / "ds")
    stats = json.loads((tmp_path / "ds" / lr.STATS_PATH).read_text())
    for key in ("observation.state", "action", "observation.images.top", "timestamp", "index"):
        assert sorted(stats[key]) == STATS, key
    assert stats["observation.state"]["count"] == [19]
    assert stats["observation.state"]["max"] == [11.0, 0.0]
    assert stats["observation.state"]["min"] == [0.0, -11.0]
    all_x = np.concatenate([np.arange(12), np.arange(7)])
    assert stats["observation.state"]["mean"][0] == pytest.approx(all_x.mean())
    assert stats["observation.state"]["std"][0] == pytest.approx(all_x.std())
    assert np.asarray(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)


def test_finalize_writes_exact_global_stats(tmp_path):
    w = _write(tmp_path / "ds", lengths=(12, 7, 30), tasks=("reach",) * 3)
    ds = w.finalize()
    stats = json.loads((tmp_path / "ds" / lr.STATS_PATH).read_text())
    x = np.concatenate([np.arange(12), np.arange(7), np.arange(30)]).astype(np.float64)
    for name, q in (("q01", 0.01), ("q10", 0.1), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)):
        assert stats["observation.state"][name][0] == pytest.approx(np.quantile(x, q)), name
    assert sorted(stats["observation.state"]) == STATS
    assert ds.num_episodes == 3
    with pytest.raises(DataError, match="nothing to finalize"):
        LeRobotV3Writer.create(tmp_path / "empty", fps=10, state_names=["x"], action_names=["x"], cameras={}).finalize()


def test_reader_round_trips_values_and_frames(tmp_path):
    _write(tmp_path / "ds")
    ds = LeRobotV3Dataset(tmp_path / "ds")
    assert (ds.num_episodes, ds.num_frames, ds.fps) == (2, 19, 15)
    ep = ds.episode(0)
    assert ep.state[5].tolist() == [5.0, -5.0]
    assert ep.action[5].tolist() == [6.0, 1.0]
    assert ep.task == "reach"
    frames = decode_all(ep.videos["top"].path)
    assert frames.shape == (12, 16, 24, 3)
    means = frames.reshape(12, -1).mean(1)
    assert np.allclose(means, 10 * np.arange(12), atol=3)  # lossy codec, right frame order
    picked = VideoReader().read(ep.videos["top"].path, ep.timestamps[[3, 7, 11]])
    assert np.allclose(picked.reshape(3, -1).mean(1), [30, 70, 110], atol=3)


def test_reader_handles_several_episodes_per_file(tmp_path):
    """LeRobot's own writer packs episodes into shared files; the reader must follow the offsets."""
    root = tmp_path / "ds"
    _write(root, lengths=(5, 4))
    a = pq.read_table(root / lr.DATA_PATH.format(chunk_index=0, file_index=0))
    b = pq.read_table(root / lr.DATA_PATH.format(chunk_index=0, file_index=1))
    import pyarrow as pa

    pq.write_table(pa.concat_tables([a, b]), root / lr.DATA_PATH.format(chunk_index=0, file_index=0))
    (root / lr.DATA_PATH.format(chunk_index=0, file_index=1)).unlink()
    eps_path = root / lr.EPISODES_PATH.format(chunk_index=0, file_index=0)
    eps = pq.read_table(eps_path).to_pylist()
    eps[1]["data/file_index"] = 0
    pq.write_table(pa.Table.from_pylist(eps), eps_path)
    ds = LeRobotV3Dataset(root)
    assert ds.episode(1).state[:, 0].tolist() == [0.0, 1.0, 2.0, 3.0]


def test_crash_mid_episode_loses_only_that_episode(tmp_path):
    root = tmp_path / "ds"
    w = _write(root)
    ep = w.start_episode("reach")
    for t in range(3):
        ep.add_frame(state=[t, t], action=[t, t], images=_frame(t))
    del w, ep  # the process dies here: the buffer never reaches save_episode
    ds = LeRobotV3Dataset(root)
    assert ds.num_episodes == 2
    w2 = LeRobotV3Writer.open(root)  # reopening cleans the half-written staging files
    assert not (root / lr.STAGING_DIR).exists()
    ep = w2.start_episode("reach")
    ep.add_frame(state=[0, 0], action=[0, 0], images=_frame(0))
    assert w2.save_episode(ep) == 2
    assert LeRobotV3Dataset(root).num_episodes == 3


def test_crash_while_committing_keeps_earlier_episodes(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    w = _write(root)
    before = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    ep = w.start_episode("reach")
    for t in range(4):
        ep.add_frame(state=[t, t], action=[t, t], images=_frame(t))
    real_write = lr.layout.atomic_write_bytes

    def dying_write(path, data):  # the machine dies while the episode table is being replaced
        if "episodes" in str(path):
            tmp = path.with_name(f".{path.name}.x.tmp")
            tmp.write_bytes(data[: len(data) // 2])
            raise OSError("power lost")
        real_write(path, data)

    monkeypatch.setattr(lr.layout, "atomic_write_bytes", dying_write)
    with pytest.raises(OSError, match="power lost"):
        w.save_episode(ep)
    monkeypatch.setattr(lr.layout, "atomic_write_bytes", real_write)
    ds = LeRobotV3Dataset(root)
    assert ds.num_episodes == 2
    assert ds.episode(1).state[:, 0].tolist() == list(range(7))
    w2 = LeRobotV3Writer.open(root)
    assert w2.num_episodes == 2
    ep = w2.start_episode("reach")
    ep.add_frame(state=[9, 9], action=[9, 9], images=_frame(9))
    w2.save_episode(ep)
    ds = LeRobotV3Dataset(root)
    assert ds.num_episodes == 3
    assert ds.episode(2).state.tolist() == [[9.0, 9.0]]
    after = {p.relative_to(root) for p in root.rglob("*") if p.is_file()}
    assert set(before) <= after


def test_writer_refuses_bad_frames_and_empty_episodes(tmp_path):
    w = LeRobotV3Writer.create(tmp_path / "ds", fps=10, state_names=["x"], action_names=["x"], cameras=CAMS)
    ep = w.start_episode("t")
    with pytest.raises(DataError, match="NaN"):
        ep.add_frame(state=[np.nan], action=[0], images=_frame(0))
    with pytest.raises(DataError, match="expected shape"):
        ep.add_frame(state=[0, 1], action=[0], images=_frame(0))
    with pytest.raises(DataError, match="expected cameras"):
        ep.add_frame(state=[0], action=[0], images={"top": _frame(0)["top"]})
    ep.add_frame(state=[0], action=[0], images=_frame(0), timestamp=0.5)
    with pytest.raises(DataError, match="not after"):
        ep.add_frame(state=[0], action=[0], images=_frame(0), timestamp=0.4)
    with pytest.raises(DataError, match="no frames"):
        w.save_episode(w.start_episode("t"))
    with pytest.raises(DataError, match="integer fps"):
        LeRobotV3Writer.create(tmp_path / "other", fps=7.5, state_names=["x"], action_names=["x"], cameras={})
    with pytest.raises(DataError, match="not empty"):
        LeRobotV3Writer.create(tmp_path / "ds", fps=10, state_names=["x"], action_names=["x"], cameras={})
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "ds").rglob("*"))
    assert [p.name for p in (tmp_path / "ds" / "meta").iterdir()] == ["info.json"]


def test_environment_state_round_trips_and_is_all_or_nothing(tmp_path):
    w = LeRobotV3Writer.create(
        tmp_path / "ds", fps=10, state_names=["x"], action_names=["x"], cameras={}, env_state_names=["a", "b"]
    )
    ep = w.start_episode("reach")
    for t in range(5):
        ep.add_frame(state=[t], action=[t], images={}, env_state=[t, -2.0 * t])
    w.save_episode(ep)
    w.finalize()
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"][lr.ENV_STATE_KEY] == {"dtype": "float32", "shape": [2], "names": ["a", "b"]}
    ds = LeRobotV3Dataset(tmp_path / "ds")
    assert ds.env_state_names == ["a", "b"]
    np.testing.assert_array_equal(ds.episode(0).env_state, [[t, -2.0 * t] for t in range(5)])
    assert (
        f"stats/{lr.ENV_STATE_KEY}/mean"
        in pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet").column_names
    )

    ep = w.start_episode("reach")
    with pytest.raises(DataError, match="declares it"):
        ep.add_frame(state=[0], action=[0], images={})  # the dataset has it: every frame carries it
    with pytest.raises(DataError, match=r"expected shape \(2,\)"):
        ep.add_frame(state=[0], action=[0], images={}, env_state=[1.0])
    ep.discard()
    plain = _write(tmp_path / "plain", lengths=(3,), tasks=("reach",))
    assert (
        LeRobotV3Dataset(plain.root).episode(0).env_state is None and LeRobotV3Dataset(plain.root).env_state_names == []
    )
    ep = plain.start_episode("reach")
    with pytest.raises(DataError, match="does not declare it"):
        ep.add_frame(state=[0, 0], action=[0, 0], images=_frame(0), env_state=[1.0])
    ep.discard()


def test_a_declared_environment_state_without_its_column_is_a_data_error(tmp_path):
    w = LeRobotV3Writer.create(tmp_path / "ds", fps=10, state_names=["x"], action_names=["x"], cameras={})
    ep = w.start_episode("reach")
    for t in range(3):
        ep.add_frame(state=[t], action=[t], images={})
    w.save_episode(ep)
    info_path = tmp_path / "ds/meta/info.json"
    info = json.loads(info_path.read_text())
    info["features"][lr.ENV_STATE_KEY] = {"dtype": "float32", "shape": [3], "names": ["a", "b", "c"]}
    info_path.write_text(json.dumps(info))
    with pytest.raises(DataError, match=r"environment_state.*column is missing"):
        LeRobotV3Dataset(tmp_path / "ds")
