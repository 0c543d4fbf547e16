"""Centralized view: streams of different rates on one clock, both reconciliations of Appendix C."""

import numpy as np
import pytest

from chorus.data.centralized import CentralizedConfig, CentralizedTeamDataset, resample_actions
from chorus.data.stats import compute_team_stats
from chorus.data.team import TeamDataset, TeamWriter
from chorus.errors import ChorusError


def _ramp_team(root, spec16, *, kinova_start=0.0, yam_start=0.0, seconds=1.0):
    """Kinova at 15 Hz and YAM at 30 Hz whose actions are their own stream time (a ramp), grippers close at 0.5 s."""
    robots = [("kinova", spec16("kinova/mobile"), "Left."), ("yam", spec16("yam/arm"), "Right.")]
    w = TeamWriter.create(root, team="ramp", task="t", robots=robots)
    ep = w.start_episode()
    for name, spec, _ in robots:
        g = spec.action_names.index("gripper")
        for k in range(int(seconds * spec.control_hz)):
            t = k / spec.control_hz
            a = np.full(spec.action_dim, t, np.float32)
            a[g] = 1.0 if t >= 0.5 else 0.0
            ep[name].add_frame(
                state=np.full(spec.state_dim, t),
                action=a,
                images={c.name: np.zeros((16, 16, 3), np.uint8) for c in spec.cameras},
            )
    w.save_episode(ep, start_time={"kinova": kinova_start, "yam": yam_start})
    return TeamDataset(root)


def test_downsample_runs_at_the_slow_rate_and_subsamples_the_fast_robot(tmp_path, spec16):
    team = _ramp_team(tmp_path / "t", spec16)
    ds = CentralizedTeamDataset(
        team, compute_team_stats(team), CentralizedConfig(rate="downsample", horizon=4, image_hw=(16, 16))
    )
    assert ds.rate == 15.0
    assert len(ds) == 15  # both streams cover 0 .. 14/15 s
    joint, pad = ds.joint_actions(0, 2)
    (ka, kb), (ya, yb) = ds.layout["kinova"], ds.layout["yam"]
    assert (kb - ka, yb - ya) == (11, 7)
    assert np.allclose(joint[:, ka], np.arange(2, 6) / 15)
    assert np.allclose(joint[:, ya], np.arange(2, 6) / 15)  # YAM frames 4, 6, 8, 10
    assert not pad.any()
    item = ds[0]
    assert item["actions"].shape == (4, 32)
    assert item["action_dim_mask"].sum() == 18
    assert sorted(item["images"]) == ["kinova.top", "kinova.wrist", "yam.top", "yam.wrist"]
    assert item["state_dim_mask"].sum() == 18


@pytest.mark.parametrize("interp", ["hold", "linear"])
def test_upsample_holds_or_interpolates_the_slow_robot(tmp_path, spec16, interp):
    team = _ramp_team(tmp_path / "t", spec16)
    ds = CentralizedTeamDataset(
        team,
        compute_team_stats(team),
        CentralizedConfig(rate="upsample", horizon=6, interpolation=interp, image_hw=(16, 16)),
    )
    assert ds.rate == 30.0
    assert len(ds) == 29  # the Kinova's last frame is at 14/15 s = tick 28
    joint, _ = ds.joint_actions(0, 0)
    ka = ds.layout["kinova"][0]
    ticks = np.arange(6) / 30
    expected = np.floor(ticks * 15 + 1e-6) / 15 if interp == "hold" else ticks
    assert np.allclose(joint[:, ka], expected, atol=1e-6)
    ya = ds.layout["yam"][0]
    assert np.allclose(joint[:, ya], ticks, atol=1e-6)  # the fast robot is sampled at its own frames


def test_gripper_dims_take_the_nearest_step_never_a_blend(tmp_path, spec16):
    team = _ramp_team(tmp_path / "t", spec16)
    ds = CentralizedTeamDataset(
        team,
        compute_team_stats(team),
        CentralizedConfig(rate="upsample", horizon=29, interpolation="linear", image_hw=(16, 16)),
    )
    joint, _ = ds.joint_actions(0, 0)
    g = ds.layout["kinova"][0] + team.robot("kinova").spec.action_names.index("gripper")
    assert set(np.unique(joint[:, g]).tolist()) == {0.0, 1.0}
    # The Kinova closes at its frame 8 (t = 0.533 s): tick 15 (0.5 s) is nearer frame 7.5 -> tie goes earlier.
    assert joint[15, g] == 0.0
    assert joint[16, g] == 1.0


def test_resample_actions_hold_linear_nearest():
    a = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 1.0]], np.float32)
    pos = np.array([0.0, 0.4, 0.6, 1.5, 2.0])
    grip = np.array([False, True])
    assert resample_actions(a, pos, grip, "hold")[:, 0].tolist() == [0.0, 0.0, 0.0, 1.0, 2.0]
    assert np.allclose(resample_actions(a, pos, grip, "linear")[:, 0], [0.0, 0.4, 0.6, 1.5, 2.0])
    assert resample_actions(a, pos, grip, "linear")[:, 1].tolist() == [0.0, 0.0, 1.0, 1.0, 1.0]


def test_start_times_align_the_streams(tmp_path, spec16):
    team = _ramp_team(tmp_path / "t", spec16, kinova_start=0.0, yam_start=0.2)
    ds = CentralizedTeamDataset(
        team, compute_team_stats(team), CentralizedConfig(rate="downsample", horizon=2, image_hw=(16, 16))
    )
    joint, _ = ds.joint_actions(0, 0)
    # The window opens when the YAM starts (0.2 s shared): Kinova's own time is 0.2 s, the YAM's 0.
    assert joint[0, ds.layout["kinova"][0]] == pytest.approx(0.2, abs=1e-6)
    assert joint[0, ds.layout["yam"][0]] == pytest.approx(0.0, abs=1e-6)
    assert ds[0]["time"] == pytest.approx(0.2)


def test_padding_past_the_team_window(tmp_path, spec16):
    team = _ramp_team(tmp_path / "t", spec16)
    ds = CentralizedTeamDataset(team, compute_team_stats(team), CentralizedConfig(horizon=5, image_hw=(16, 16)))
    item = ds[len(ds) - 2]
    assert item["action_is_pad"].tolist() == [False, False, True, True, True]


def test_joint_action_beyond_32_dims_is_refused(tmp_path, spec16):
    robots = [(f"k{i}", spec16("kinova/mobile"), "r") for i in range(3)]
    w = TeamWriter.create(tmp_path / "t", team="big", task="t", robots=robots)
    ep = w.start_episode()
    for name, spec, _ in robots:
        ep[name].add_frame(
            state=np.zeros(11),
            action=np.zeros(11),
            images={c.name: np.zeros((16, 16, 3), np.uint8) for c in spec.cameras},
        )
    w.save_episode(ep)
    team = TeamDataset(tmp_path / "t")
    with pytest.raises(ChorusError, match="33/33 dims"):
        CentralizedTeamDataset(team, compute_team_stats(team))
