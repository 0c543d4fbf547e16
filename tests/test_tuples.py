"""Per-robot tuples: right slices, right masks, and never a teammate's data."""

import numpy as np
import pytest
import torch

from chorus.data.stats import compute_team_stats
from chorus.data.team import TeamDataset
from chorus.data.tuples import TeamTupleDataset, TupleConfig, split_episodes
from chorus.errors import ChorusError

from .conftest import SIGNATURE_COLORS, write_signature_team

LENGTHS = [{"kinova": 6, "yam": 12, "arx": 4}, {"kinova": 5, "yam": 9, "arx": 7}]


def _robots(spec16):
    return [
        ("kinova", spec16("kinova/mobile"), "You take it."),
        ("yam", spec16("yam/arm"), "You give it."),
        ("arx", spec16("arx/arm"), "You watch."),
    ]


@pytest.fixture
def sig_team(tmp_path, spec16):
    return TeamDataset(write_signature_team(tmp_path / "sig", _robots(spec16), LENGTHS))


def _assert_own_data(ds: TeamTupleDataset, i: int) -> None:
    raw = ds.raw(i)
    r = raw["robot"].index
    k = raw["frame_index"]
    own = 1000.0 * (r + 1)
    # Values of robot r lie in [own, own + 999]; any teammate's would be off by >= 1000.
    assert np.all((raw["state"] >= own) & (raw["state"] < own + 1000))
    assert np.all((-raw["actions"] >= own) & (-raw["actions"] < own + 1000))
    assert raw["state"][0] == own + k
    for img in raw["images"].values():
        assert np.argmax(img.reshape(-1, 3).mean(0)) == int(np.argmax(SIGNATURE_COLORS[r]))
    item = ds[i]
    assert item["robot"] == raw["robot"].name
    assert item["prompt"].startswith(raw["robot"].spec.token)
    other_tokens = {rb.spec.token for rb in ds.team.robots} - {raw["robot"].spec.token}
    assert not any(t in item["prompt"] for t in other_tokens)
    # Transforms use this robot's stats only: undoing them gives back its own values.
    pipe = ds.pipelines[r]
    back = pipe.outputs(item["actions"].numpy(), clip=False)
    assert np.allclose(back, raw["actions"], atol=1e-2)


def test_no_tuple_ever_contains_another_robots_data(sig_team):
    ds = TeamTupleDataset(sig_team, compute_team_stats(sig_team), TupleConfig(horizon=5, image_hw=(16, 16)))
    assert len(ds) == sum(sum(lens.values()) for lens in LENGTHS)
    for i in range(len(ds)):
        _assert_own_data(ds, i)


def test_a_robots_tuples_do_not_change_when_a_teammates_data_does(tmp_path, spec16):
    robots = _robots(spec16)
    a = TeamDataset(write_signature_team(tmp_path / "a", robots, LENGTHS))
    # Same team except the YAM's data: other values, other episode lengths.
    other = [dict(lens, yam=lens["yam"] + 3) for lens in LENGTHS]
    w = write_signature_team(
        tmp_path / "b", [robots[0], ("yam", robots[1][1], "Something else."), robots[2]], other, salt={"yam": 500.0}
    )
    b = TeamDataset(w)
    stats_a, stats_b = compute_team_stats(a), compute_team_stats(b)
    assert stats_a["kinova"] == stats_b["kinova"]
    cfg = TupleConfig(horizon=4, image_hw=(16, 16))
    da, db = TeamTupleDataset(a, stats_a, cfg), TeamTupleDataset(b, stats_b, cfg)
    for name in ("kinova", "arx"):
        (a0, a1), (b0, b1) = da.robot_ranges[name], db.robot_ranges[name]
        assert a1 - a0 == b1 - b0
        for ia, ib in zip(range(a0, a1), range(b0, b1), strict=True):
            x, y = da[ia], db[ib]
            for key in ("state", "actions", "action_is_pad", "action_dim_mask"):
                assert torch.equal(x[key], y[key]), key
            for slot in x["images"]:
                assert torch.equal(x["images"][slot], y["images"][slot])
            assert x["prompt"] == y["prompt"]


def test_action_chunks_pad_past_the_episode_end(sig_team):
    ds = TeamTupleDataset(sig_team, compute_team_stats(sig_team), TupleConfig(horizon=5, image_hw=(16, 16)))
    a0, _ = ds.robot_ranges["kinova"]
    # Kinova episode 0 has 6 frames: frame 3's chunk is frames 3, 4, 5, then two pads repeating frame 5.
    raw = ds.raw(a0 + 3)
    assert (-raw["actions"][:, 0]).tolist() == [1003.0, 1004.0, 1005.0, 1005.0, 1005.0]
    assert raw["action_is_pad"].tolist() == [False, False, False, True, True]
    assert ds[a0 + 3]["action_is_pad"].tolist() == [False, False, False, True, True]
    assert not ds.raw(a0)["action_is_pad"].any()


def test_padding_to_32_dims_with_masks(sig_team):
    ds = TeamTupleDataset(sig_team, compute_team_stats(sig_team), TupleConfig(horizon=3, image_hw=(8, 8)))
    for name, dim in (("kinova", 11), ("yam", 7), ("arx", 7)):
        item = ds[ds.robot_ranges[name][0]]
        assert item["actions"].shape == (3, 32)
        assert item["action_dim_mask"].tolist() == [True] * dim + [False] * (32 - dim)
        assert torch.all(item["actions"][:, dim:] == 0)
        assert item["state"].shape == (32,)
        assert item["state_dim_mask"].sum() == dim
        assert item["images"]["top"].shape == (8, 8, 3)
        assert item["images"]["top"].dtype == torch.uint8
        assert item["image_masks"]["wrist"].item() is True


def test_cached_and_decoded_frames_agree(sig_team):
    stats = compute_team_stats(sig_team)
    video = TeamTupleDataset(sig_team, stats, TupleConfig(horizon=2, image_hw=(16, 16)))
    memory = TeamTupleDataset(sig_team, stats, TupleConfig(horizon=2, image_hw=(16, 16), frame_source="memory"))
    memory.preload(show_progress=False)
    for i in range(0, len(video), 3):
        for slot in video[i]["images"]:
            assert torch.equal(video[i]["images"][slot], memory[i]["images"][slot])


def test_preload_refuses_beyond_its_memory_budget(sig_team):
    ds = TeamTupleDataset(
        sig_team, compute_team_stats(sig_team), TupleConfig(horizon=2, image_hw=(16, 16), memory_budget_gb=1e-6)
    )
    with pytest.raises(ChorusError, match="memory_budget_gb"):
        ds.preload(show_progress=False)
    with pytest.raises(ChorusError, match="memory_budget_gb"):
        TeamTupleDataset(
            sig_team,
            compute_team_stats(sig_team),
            TupleConfig(horizon=2, image_hw=(16, 16), frame_source="memory", memory_budget_gb=1e-6),
        )


def test_missing_stats_say_which_command_computes_them(sig_team):
    with pytest.raises(ChorusError, match="chorus data stats"):
        TeamTupleDataset(sig_team)


def test_episode_split_holds_out_whole_episodes():
    train, val = split_episodes(10, 0.2, seed=1)
    assert len(val) == 2
    assert sorted(train + val) == list(range(10))
    assert split_episodes(10, 0.2, seed=1) == (train, val)
    assert split_episodes(1, 0.5) == ([0], [])


def test_at_frame_finds_one_tuple_per_episode_of_that_robot(sig_team):
    ds = TeamTupleDataset(sig_team, compute_team_stats(sig_team), TupleConfig(horizon=2, image_hw=(16, 16)))
    for robot in (r.name for r in ds.team.robots):
        firsts = [ds[int(i)] for i in ds.at_frame(robot, 0)]
        assert len(firsts) == len(ds.robot_episodes[robot])
        assert {it["robot"] for it in firsts} == {robot} and {it["frame_index"] for it in firsts} == {0}
        assert sorted(it["episode_index"] for it in firsts) == sorted(ds.robot_episodes[robot])
