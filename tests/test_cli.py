"""The `chorus` CLI, and one-line errors for every kind of bad input (nothing written)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from chorus.cli import main
from chorus.data import lerobot_v3 as lr
from chorus.data.lerobot_v3 import LeRobotV3Writer
from chorus.data.stats import load_stats
from tests.helpers import run


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


def test_help_lists_every_group(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for word in ("data", "embodiments", "model", "sim", "demo", "validate", "team-create"):
        assert word in out


@pytest.mark.parametrize(
    "command",
    [
        ["data", "info"], ["data", "validate"], ["data", "team-create"], ["embodiments", "show"],
        ["model", "memory"], ["model", "inspect"], ["sim", "collect"], ["sim", "perturb"], ["serve"],
        ["rollout"], ["experiment"], ["eval", "grasps"], ["eval", "probe"], ["demo"],
    ],
)  # fmt: skip
def test_every_command_parses_its_flags(command, capsys):
    """Each command's flags build (tyro refuses clashing names only when a command is parsed)."""
    with pytest.raises(SystemExit) as e:
        main([*command, "--help"])
    assert e.value.code == 0, capsys.readouterr().err
    assert "usage: chorus " + " ".join(command) in capsys.readouterr().out


def test_demo_and_experiment_take_the_evaluation_under_eval(capsys):
    """`chorus demo --episodes` is its demonstrations, `--eval.episodes` the rollouts: no clash."""
    import tyro

    from chorus.commands.demo import Demo
    from chorus.commands.experiment import ExperimentCommand

    d = tyro.cli(Demo, args=["--episodes", "7", "--eval.episodes", "3", "--eval.noise-scale", "1"])
    assert (d.settings.episodes, d.settings.eval.episodes, d.settings.eval.noise_scale) == (7, 3, 1.0)
    x = tyro.cli(ExperimentCommand, args=["q1", "--steps", "5", "--eval.episodes", "4", "--tasks", "handover"])
    assert (x.harness.budget.steps, x.eval.episodes, x.harness.tasks) == (5, 4, ("handover",))


def test_console_script_is_installed():
    exe = Path(sys.executable).parent / "chorus"
    r = subprocess.run([str(exe), "embodiments", "list"], capture_output=True, text=True, check=False)
    assert r.returncode == 0
    assert "kinova/mobile" in r.stdout


def test_info_validate_stats(capsys, toy_team):
    code, out, _ = run(capsys, "data", "info", toy_team)
    assert code == 0
    assert "kinova" in out
    assert "33.3%" in out  # YAM at 30 Hz has twice the Kinova's tuples under uniform sampling
    assert "missing" in out  # norm stats not computed yet
    code, out, _ = run(capsys, "data", "validate", toy_team)
    assert code == 0
    assert "ok: team 'toy_lift' is valid" in out
    code, out, _ = run(capsys, "data", "stats", toy_team)
    assert code == 0
    stats = load_stats(toy_team / "norm_stats.json")
    assert set(stats) == {"kinova", "yam"}
    assert "ee_qx" in out  # constant quaternion dims are reported as not scaled


def test_embodiments_show(capsys):
    code, out, _ = run(capsys, "embodiments", "show", "yam/arm")
    assert code == 0
    assert "gripper" in out
    code, _, err = run(capsys, "embodiments", "show", "yamm/arm")
    assert code == 2
    assert "did you mean 'yam/arm'" in err


def test_synth_refuses_to_overwrite(capsys, tmp_path):
    (tmp_path / "x").mkdir()
    code, _, err = run(capsys, "data", "synth", tmp_path / "x")
    assert code == 2
    assert "already exists" in err


# ------------------------------------------------------------------------------------------ bad input
def _rewrite_data(team: Path, robot: str, fn) -> Path:
    path = team / "robots" / robot / lr.DATA_PATH.format(chunk_index=0, file_index=1)
    table = pq.read_table(path)
    pq.write_table(fn(table), path)
    return path


def _set_column(table: pa.Table, name: str, values) -> pa.Table:
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), values)


def _nan_action(table):
    a = np.asarray(table.column("action").to_pylist(), np.float32)
    a[2, 0] = np.nan
    return _set_column(table, "action", pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1]))


def _swap_timestamps(table):
    ts = table.column("timestamp").to_numpy().copy()
    ts[[3, 4]] = ts[[4, 3]]
    return _set_column(table, "timestamp", pa.array(ts))


def _edit_json(path: Path, fn) -> None:
    obj = json.loads(path.read_text())
    fn(obj)
    path.write_text(json.dumps(obj))


def _manifest(team: Path, fn) -> None:
    _edit_json(team / "team.json", fn)


def _unknown_embodiment(m):
    m["robots"][1]["embodiment"] = "yamm/arm"
    m["robots"][1]["spec"] = None


def _camera_size_mismatch(m):
    m["robots"][0]["spec"]["cameras"][0]["height"] = 480


def _drop_camera_feature(info):
    del info["features"]["observation.images.wrist"]


def _more_than_32(team: Path) -> None:
    """The Kinova recorded with 33 action dims: info.json and every data file agree on it."""
    _edit_json(team / "robots/kinova/meta/info.json", lambda i: i["features"]["action"].update(shape=[33]))
    for path in sorted((team / "robots/kinova/data").rglob("*.parquet")):
        table = pq.read_table(path)
        a = np.asarray(table.column("action").to_pylist(), np.float32)
        a = np.concatenate([a, np.zeros((len(a), 33 - a.shape[1]), np.float32)], axis=1)
        i = table.schema.get_field_index("action")
        pq.write_table(table.set_column(i, "action", pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), 33)),
                       path)  # fmt: skip


def _drop_state_value(table):
    """State vectors of 10 values where info.json (and the embodiment) say 11."""
    s = np.asarray(table.column("observation.state").to_pylist(), np.float32)[:, :-1]
    i = table.schema.get_field_index("observation.state")
    return table.set_column(i, "observation.state", pa.FixedSizeListArray.from_arrays(pa.array(s.reshape(-1)), 10))


def _frame_gap(table):
    f = table.column("frame_index").to_numpy().copy()
    f[5:] += 1  # a frame lost in the middle of the episode
    return _set_column(table, "frame_index", pa.array(f))


def _shift_index(table):
    return _set_column(table, "index", pa.array(table.column("index").to_numpy() + 3))


def _swap_episode_rows(team: Path) -> None:
    """Episodes 0 and 1 of the YAM swap their lengths and row ranges in the episodes table."""
    path = team / "robots/yam" / lr.EPISODES_PATH.format(chunk_index=0, file_index=0)
    rows = pq.read_table(path).to_pylist()
    for key in ("length", "dataset_from_index", "dataset_to_index"):
        rows[0][key], rows[1][key] = rows[1][key], rows[0][key]
    pq.write_table(pa.Table.from_pylist(rows), path)


def _symlink_loop(team: Path) -> None:
    path = team / "robots/kinova/meta/stats.json"
    info = team / "robots/kinova/meta/info.json"
    info.unlink()
    info.symlink_to(info.name)  # info.json -> info.json
    path.touch()


BAD = {
    # case: (damage, file expected in the message, field expected in the message)
    "missing robot dataset": (lambda t: shutil.rmtree(t / "robots" / "yam"), "robots/yam", "robots.yam.dataset"),
    "episode counts differ": (
        lambda t: LeRobotV3Writer.open(t / "robots" / "yam").truncate(2),
        "robots/yam/meta/info.json",
        "total_episodes",
    ),
    "empty episode": (lambda t: _rewrite_data(t, "yam", lambda tb: tb.slice(0, 0)), "robots/yam/data", "episode"),
    "non-monotonic timestamps": (
        lambda t: _rewrite_data(t, "kinova", _swap_timestamps),
        "robots/kinova/data",
        "timestamp",
    ),
    "fps differs from manifest": (
        lambda t: _edit_json(t / "robots/yam/meta/info.json", lambda i: i.update(fps=15)),
        "robots/yam/meta/info.json",
        "fps",
    ),
    "NaN in action": (lambda t: _rewrite_data(t, "yam", _nan_action), "robots/yam/data", "action"),
    "more than 32 action dims": (_more_than_32, "robots/kinova/meta/info.json", "features.action.shape"),
    "state narrower than info.json says": (
        lambda t: _rewrite_data(t, "kinova", _drop_state_value),
        "robots/kinova/data/chunk-000/file-001.parquet",
        "observation.state: episode 1: vectors of 10 values, but info.json says 11",
    ),
    "a frame_index gap": (
        lambda t: _rewrite_data(t, "yam", _frame_gap),
        "robots/yam/data/chunk-000/file-001.parquet",
        "frame_index: episode 1: frames must be numbered 0..",
    ),
    "index column off the episodes table": (
        lambda t: _rewrite_data(t, "yam", _shift_index),
        "robots/yam/meta/episodes/chunk-000/file-000.parquet",
        "dataset_from_index: episode 1: the episodes table says rows 30..59, file-001.parquet numbers them 33..62",
    ),
    "swapped episodes-table rows": (
        _swap_episode_rows,
        "robots/yam/meta/episodes/chunk-000/file-000.parquet",
        "dataset_from_index: episode 0: the episodes table says rows",
    ),
    "info.json total_frames wrong": (
        lambda t: _edit_json(
            t / "robots/kinova/meta/info.json", lambda i: i.update(total_frames=i["total_frames"] + 7)
        ),
        "robots/kinova/meta/info.json",
        "total_frames",
    ),
    "info.json total_episodes wrong": (
        lambda t: _edit_json(t / "robots/yam/meta/info.json", lambda i: i.update(total_episodes=5)),
        "robots/yam/meta/info.json",
        "total_episodes",
    ),
    "a symlink loop": (_symlink_loop, "robots/kinova/meta/info.json", "is a symlink loop"),
    "a 0-byte mp4": (
        lambda t: (t / "robots/yam/videos/observation.images.wrist/chunk-000/file-001.mp4").write_bytes(b""),
        "observation.images.wrist/chunk-000/file-001.mp4",
        "video",
    ),
    "unknown embodiment": (lambda t: _manifest(t, _unknown_embodiment), "team.json", "robots.yam.embodiment"),
    "missing camera feature": (
        lambda t: _edit_json(t / "robots/kinova/meta/info.json", _drop_camera_feature),
        "robots/kinova/meta/info.json",
        "features.observation.images.wrist",
    ),
    "camera size differs from the spec": (
        lambda t: _manifest(t, _camera_size_mismatch),
        "robots/kinova/meta/info.json",
        "features.observation.images.top.shape",
    ),
    "missing camera stream file": (
        lambda t: (t / "robots/yam/videos/observation.images.top/chunk-000/file-001.mp4").unlink(),
        "observation.images.top/chunk-000/file-001.mp4",
        "observation.images.top",
    ),
    "corrupted parquet": (
        lambda t: (t / "robots/kinova" / lr.DATA_PATH.format(chunk_index=0, file_index=0)).write_bytes(b"PAR1garbage"),
        "robots/kinova/data/chunk-000/file-000.parquet",
        "data",
    ),
    "truncated mp4": (
        lambda t: _truncate(t / "robots/kinova/videos/observation.images.wrist/chunk-000/file-002.mp4"),
        "observation.images.wrist/chunk-000/file-002.mp4",
        "video",
    ),
}


#: Damage that stats never trips on (it reads no video and no totals); validate must still catch it.
VALIDATE_ONLY = ("truncated mp4", "a 0-byte mp4", "info.json total_frames wrong", "info.json total_episodes wrong")


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_gets_a_one_line_error_and_writes_nothing(capsys, toy_team, case):
    damage, where, field = BAD[case]
    damage(toy_team)
    before = snapshot(toy_team)
    for cmd in (["data", "validate"], ["data", "stats"]):
        if case in VALIDATE_ONLY and cmd[1] == "stats":
            continue  # stats read numeric data only and rely on no totals; validate checks these
        code, out, err = run(capsys, *cmd, toy_team)
        assert code == 2, (case, cmd, out)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1, err
        assert lines[0].startswith("error: ")
        assert where in lines[0], lines[0]
        assert field in lines[0], lines[0]
        assert "Traceback" not in err
    assert snapshot(toy_team) == before
    assert not (toy_team / "norm_stats.json").exists()


def test_truncated_mp4_also_fails_when_decoding_a_tuple(toy_team):
    from chorus.data.stats import compute_team_stats
    from chorus.data.team import TeamDataset
    from chorus.data.tuples import TeamTupleDataset, TupleConfig
    from chorus.errors import DataError

    _truncate(toy_team / "robots/kinova/videos/observation.images.top/chunk-000/file-000.mp4")
    team = TeamDataset(toy_team)
    ds = TeamTupleDataset(team, compute_team_stats(team), TupleConfig(horizon=2, image_hw=(16, 16)))
    with pytest.raises(DataError, match=r"file-000\.mp4: video"):
        for i in range(*ds.robot_ranges["kinova"]):
            ds[i]


# ------------------------------------------------------------------------------------------ team-create
def _standalone(root: Path, episodes: int, fps: int = 30, action_dims: int = 7, cams=("top", "wrist")) -> Path:
    w = LeRobotV3Writer.create(
        root,
        fps=fps,
        state_names=[f"s{i}" for i in range(7)],
        action_names=[f"a{i}" for i in range(action_dims)],
        cameras=dict.fromkeys(cams, (16, 16)),
    )
    for e in range(episodes):
        ep = w.start_episode("hand over")
        for _ in range(3 + e):
            ep.add_frame(
                state=np.zeros(7),
                action=np.zeros(action_dims),
                images={c: np.zeros((16, 16, 3), np.uint8) for c in cams},
            )
        w.save_episode(ep)
    return root


def _spec_file(tmp_path: Path, robots: list[dict], **extra) -> Path:
    p = tmp_path / "team_spec.json"
    p.write_text(json.dumps({"team": "imported", "task": "hand over the book", "robots": robots, **extra}))
    return p


def test_team_create_imports_existing_recordings(capsys, tmp_path):
    _standalone(tmp_path / "yam_rec", 2)
    _standalone(tmp_path / "arx_rec", 2, fps=10, cams=("head", "hand"))
    spec = _spec_file(
        tmp_path,
        [
            {"name": "yam", "embodiment": "yam/arm", "role": "You hold it.", "dataset": "yam_rec"},
            {
                "name": "arx",
                "embodiment": "arx/arm",
                "role": "You take it.",
                "dataset": str(tmp_path / "arx_rec"),
                "cameras": {"top": "head", "wrist": "hand"},
            },
        ],
        start_times=[{"yam": 0.0, "arx": 0.1}, {"yam": 5.0, "arx": 5.0}],
    )
    code, _, err = run(capsys, "data", "team-create", spec, "--out", tmp_path / "team")
    assert code == 0, err
    assert (tmp_path / "team" / "robots" / "arx" / "meta" / "info.json").is_file()
    from chorus.data.team import TeamDataset

    team = TeamDataset(tmp_path / "team")
    assert team.start_time(0, "arx") == 0.1
    assert team.robot("arx").dataset_camera("top") == "head"
    code, _out, _ = run(capsys, "data", "validate", tmp_path / "team")
    assert code == 0
    code, _, _ = run(capsys, "data", "team-create", spec, "--out", tmp_path / "linked", "--link")
    assert code == 0
    assert not (tmp_path / "linked" / "robots").exists()


@pytest.mark.parametrize(
    ("case", "msg"),
    [
        ("episode counts", "episode counts differ"),
        ("unknown embodiment", "did you mean"),
        ("missing dataset", "robot dataset is missing"),
        ("too many dims", "more than the 32"),
        ("fps", "runs at 30 Hz"),
        ("missing camera", "camera stream of 'yam' is missing"),
    ],
)
def test_team_create_rejects_bad_input_and_writes_nothing(capsys, tmp_path, case, msg):
    _standalone(tmp_path / "a", 2)
    _standalone(
        tmp_path / "b",
        3 if case == "episode counts" else 2,
        action_dims=33 if case == "too many dims" else 7,
        fps=15 if case == "fps" else 30,
        cams=("top",) if case == "missing camera" else ("top", "wrist"),
    )
    robots = [
        {"name": "kinova", "embodiment": "yam/arm", "role": "x", "dataset": "a"},
        {"name": "yam", "embodiment": "yam/arm", "role": "y", "dataset": "b"},
    ]
    if case == "unknown embodiment":
        robots[1]["embodiment"] = "yamm/arm"
    if case == "missing dataset":
        robots[1]["dataset"] = "nope"
    spec = _spec_file(tmp_path, robots)
    code, _, err = run(capsys, "data", "team-create", spec, "--out", tmp_path / "team")
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert msg in err
    assert not (tmp_path / "team").exists()
    assert not any(p.name.endswith(".partial") for p in tmp_path.iterdir())


def test_an_unwritable_team_is_one_line_and_keeps_the_team(capsys, toy_team, monkeypatch):
    real_open = Path.open

    def refuse(self: Path, mode: str = "r", *args, **kwargs):
        if "w" in mode and toy_team in self.parents:  # the user may read the team but not write into it
            raise PermissionError(13, "Permission denied", str(self))
        return real_open(self, mode, *args, **kwargs)

    before = snapshot(toy_team)
    monkeypatch.setattr(Path, "open", refuse)
    code, _, err = run(capsys, "data", "stats", toy_team)
    assert code == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {toy_team}/") and lines[0].endswith(": Permission denied")
    assert snapshot(toy_team) == before
