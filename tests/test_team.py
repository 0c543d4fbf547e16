import json

import numpy as np
import pytest

from chorus.data.lerobot_v3 import LeRobotV3Dataset
from chorus.data.manifest import load_manifest
from chorus.data.team import TeamDataset, TeamWriter
from chorus.errors import DataError

from .conftest import write_signature_team


def _robots(spec16):
    return [("kinova", spec16("kinova/mobile"), "You take the book."), ("yam", spec16("yam/arm"), "You hold it out.")]


def test_each_robot_is_a_lerobot_dataset_at_its_own_rate(tmp_path, spec16):
    root = write_signature_team(
        tmp_path / "t",
        _robots(spec16),
        [{"kinova": 6, "yam": 12}, {"kinova": 3, "yam": 5}],
        start_times=[{"kinova": 10.0, "yam": 10.02}, {"kinova": 20.0, "yam": 19.9}],
    )
    for name, fps, frames in (("kinova", 15, 9), ("yam", 30, 17)):
        ds = LeRobotV3Dataset(root / "robots" / name)
        assert (ds.fps, ds.num_episodes, ds.num_frames) == (fps, 2, frames)
    team = TeamDataset(root)
    assert team.num_episodes == 2
    assert team.start_time(1, "yam") == 19.9
    m = json.loads((root / "team.json").read_text())
    assert m["episode_rule"] == "index"
    assert m["robots"][0]["spec"]["token"] == "<Kinova>"
    assert team.robot("yam").prompt == "<YAM> You hold it out. Task: prove isolation"
    assert TeamWriter.open(root).finalize().num_episodes == 2


def test_manifest_round_trip(tmp_path, spec16):
    root = write_signature_team(tmp_path / "t", _robots(spec16), [{"kinova": 2, "yam": 2}])
    m = load_manifest(root)
    m.save(tmp_path)
    assert load_manifest(tmp_path) == m


def test_failed_team_commit_rolls_back_every_robot(tmp_path, spec16, monkeypatch):
    root = write_signature_team(tmp_path / "t", _robots(spec16), [{"kinova": 2, "yam": 3}])
    w = TeamWriter.open(root)
    ep = w.start_episode()
    for name, spec, _ in _robots(spec16):
        for _ in range(2):
            ep[name].add_frame(
                state=np.zeros(spec.state_dim),
                action=np.zeros(spec.action_dim),
                images={c.name: np.zeros((16, 16, 3), np.uint8) for c in spec.cameras},
            )
    real = type(w.writers["yam"]).save_episode

    def fail_for_yam(self, buffer):
        if self.root.name == "yam":
            raise OSError("disk full")
        return real(self, buffer)

    monkeypatch.setattr(type(w.writers["yam"]), "save_episode", fail_for_yam)
    with pytest.raises(OSError, match="disk full"):
        w.save_episode(ep)
    team = TeamDataset(root)
    assert team.num_episodes == 1
    assert team.uncommitted_episodes() == {}  # kinova's half of the failed episode was rolled back


def test_crash_between_robot_commits_keeps_the_team_readable(tmp_path, spec16):
    robots = _robots(spec16)
    root = write_signature_team(tmp_path / "t", robots, [{"kinova": 2, "yam": 3}])
    # Simulate a crash after kinova committed episode 1 but before yam and the manifest did.
    w = TeamWriter.open(root)
    ep = w.start_episode()
    spec = robots[0][1]
    ep["kinova"].add_frame(
        state=np.zeros(spec.state_dim),
        action=np.zeros(spec.action_dim),
        images={c.name: np.zeros((16, 16, 3), np.uint8) for c in spec.cameras},
    )
    w.writers["kinova"].save_episode(ep["kinova"])
    ep["yam"].discard()
    team = TeamDataset(root)
    assert team.num_episodes == 1
    assert team.uncommitted_episodes() == {"kinova": 1}
    w2 = TeamWriter.open(root)  # reopening for writing drops the uncommitted half-episode
    assert w2.writers["kinova"].num_episodes == 1
    assert TeamDataset(root).uncommitted_episodes() == {}


def test_team_writer_refuses_empty_robot_streams(tmp_path, spec16):
    w = TeamWriter.create(tmp_path / "t", team="x", task="y", robots=_robots(spec16))
    ep = w.start_episode()
    spec = _robots(spec16)[0][1]
    ep["kinova"].add_frame(
        state=np.zeros(spec.state_dim),
        action=np.zeros(spec.action_dim),
        images={c.name: np.zeros((16, 16, 3), np.uint8) for c in spec.cameras},
    )
    with pytest.raises(DataError, match=r"\['yam'\] recorded no frames"):
        w.save_episode(ep)
    with pytest.raises(DataError, match="no episodes"):
        TeamDataset(tmp_path / "t")
