import gc
from collections import Counter

import numpy as np
import pytest
import torch

from chorus.data.sampler import RobotSampler, describe_shares, make_dataloader, robot_shares
from chorus.data.stats import compute_team_stats
from chorus.data.team import TeamDataset
from chorus.data.tuples import TeamTupleDataset, TupleConfig
from chorus.errors import ChorusError

from .conftest import write_signature_team


@pytest.fixture(scope="module")
def three_robot(tmp_path_factory):
    from chorus.data.synthetic import small_camera_spec

    robots = [
        ("kinova", small_camera_spec("kinova/mobile", 8), "Open the door."),
        ("yam_1", small_camera_spec("yam/mobile", 8), "Left side."),
        ("yam_2", small_camera_spec("yam/mobile", 8), "Right side."),
    ]
    team = TeamDataset(
        write_signature_team(tmp_path_factory.mktemp("s") / "t", robots, [{"kinova": 10, "yam_1": 20, "yam_2": 20}] * 2)
    )
    return TeamTupleDataset(team, compute_team_stats(team), TupleConfig(horizon=2, image_hw=(8, 8)))


def test_shares_for_each_weighting():
    counts = {"kinova": 100, "yam_1": 200, "yam_2": 200}
    assert robot_shares(counts, "uniform") == {"kinova": 0.2, "yam_1": 0.4, "yam_2": 0.4}
    assert robot_shares(counts, "balanced") == pytest.approx({"kinova": 1 / 3, "yam_1": 1 / 3, "yam_2": 1 / 3})
    # The paper's three-robot team: Kinova tuples x2.
    assert robot_shares(counts, {"kinova": 2.0}) == pytest.approx({"kinova": 1 / 3, "yam_1": 1 / 3, "yam_2": 1 / 3})
    assert robot_shares(counts, {"kinova": 2.0, "yam_1": 0.5}) == pytest.approx(
        {"kinova": 200 / 500, "yam_1": 100 / 500, "yam_2": 200 / 500}
    )


@pytest.mark.parametrize(
    ("weighting", "msg"),
    [
        ("balancd", "did you mean 'balanced'"),
        ({"kinnova": 2.0}, "unknown robot"),
        ({"kinova": -1.0}, "non-negative"),
        ({"kinova": 0.0, "yam_1": 0.0, "yam_2": 0.0}, "nothing to sample"),
    ],
)
def test_bad_weightings_are_explained(weighting, msg):
    with pytest.raises(ChorusError, match=msg):
        robot_shares({"kinova": 1, "yam_1": 1, "yam_2": 1}, weighting)


@pytest.mark.parametrize("weighting", ["uniform", "balanced", {"kinova": 2.0}])
def test_drawn_shares_match_reported_shares(three_robot, weighting):
    sampler = RobotSampler(three_robot, weighting, num_samples=20000, seed=3)
    idx = np.fromiter(iter(sampler), dtype=np.int64)
    drawn = Counter()
    for name, (a, b) in three_robot.robot_ranges.items():
        drawn[name] = int(((idx >= a) & (idx < b)).sum())
    for name, share in sampler.shares().items():
        assert drawn[name] / len(idx) == pytest.approx(share, abs=0.015)
    # Within a robot, tuples are drawn uniformly: every one of them shows up.
    a, b = three_robot.robot_ranges["kinova"]
    assert set(idx[(idx >= a) & (idx < b)].tolist()) == set(range(a, b))


def test_tuple_weights_draw_early_frames_more_often_and_keep_the_robots_shares(three_robot):
    t = three_robot.start_times()
    kinova, yam = three_robot.robot_ranges["kinova"], three_robot.robot_ranges["yam_1"]
    np.testing.assert_allclose(t[kinova[0] : kinova[0] + 10], np.arange(10) / 15)  # 15 Hz
    np.testing.assert_allclose(t[yam[0] : yam[0] + 20], np.arange(20) / 30)  # 30 Hz
    early = t < 0.2  # 3 of the Kinova's 10 frames an episode, 6 of a YAM's 20
    w = np.where(early, 5.0, 1.0)
    sampler = RobotSampler(three_robot, "balanced", num_samples=30000, seed=3, tuple_weights=w)
    idx = np.fromiter(iter(sampler), dtype=np.int64)
    for a, b in three_robot.robot_ranges.values():
        mine = idx[(idx >= a) & (idx < b)]
        assert len(mine) / len(idx) == pytest.approx(1 / 3, abs=0.015)  # shares as without weights
        assert early[mine].mean() == pytest.approx(15 / 22, abs=0.02)  # 3 x 5 / (3 x 5 + 7), 30 / 44 alike
        assert set(mine.tolist()) == set(range(a, b))  # late frames are still drawn
    plain = np.fromiter(iter(RobotSampler(three_robot, "balanced", num_samples=30000, seed=3)), dtype=np.int64)
    assert early[plain].mean() == pytest.approx(0.3, abs=0.02)


def test_bad_tuple_weights_are_explained(three_robot):
    n = len(three_robot)
    with pytest.raises(ChorusError, match="finite non-negative"):
        RobotSampler(three_robot, tuple_weights=np.ones(n - 1))
    with pytest.raises(ChorusError, match="finite non-negative"):
        RobotSampler(three_robot, tuple_weights=np.full(n, -1.0))
    w = np.ones(n)
    a, b = three_robot.robot_ranges["yam_2"]
    w[a:b] = 0.0
    with pytest.raises(ChorusError, match="leave robot 'yam_2' nothing to sample"):
        RobotSampler(three_robot, tuple_weights=w)


def test_sampler_is_deterministic_per_seed_and_epoch(three_robot):
    s = RobotSampler(three_robot, "balanced", num_samples=50, seed=7)
    first = list(s)
    assert list(s) == first
    s.set_epoch(1)
    assert list(s) != first
    assert list(RobotSampler(three_robot, "balanced", num_samples=50, seed=8)) != first
    ranks = [list(RobotSampler(three_robot, "uniform", num_samples=50, seed=7, rank=r, world_size=2)) for r in (0, 1)]
    assert ranks[0] != ranks[1]


def test_dataloader_with_workers_gives_the_same_batches(three_robot):
    def batches(workers):
        loader = make_dataloader(
            three_robot, batch_size=8, weighting={"kinova": 2.0}, num_samples=32, num_workers=workers, seed=1
        )
        return [(b["robot"], b["state"]) for b in loader]

    serial, parallel = batches(0), batches(2)
    assert len(serial) == 4
    for (ra, sa), (rb, sb) in zip(serial, parallel, strict=True):
        assert ra == rb
        assert torch.equal(sa, sb)
    b = next(iter(make_dataloader(three_robot, batch_size=4, num_samples=4)))
    assert b["actions"].shape == (4, 2, 32)
    assert b["images"]["top"].shape == (4, 8, 8, 3)
    assert len(b["prompt"]) == 4


def test_describe_shares_reports_weights(three_robot):
    s = RobotSampler(three_robot, {"kinova": 2.0})
    rows = {r["robot"]: r for r in describe_shares(s, three_robot)}
    assert rows["kinova"]["weight"] == 2.0
    assert rows["yam_1"]["weight"] == 1.0
    assert sum(r["share"] for r in rows.values()) == pytest.approx(1.0)
    assert rows["kinova"]["share"] == pytest.approx(40 / 120)


def test_workers_forked_after_the_main_process_decoded_frames(three_robot):
    """Decoder threads and open containers of the parent must not hang forked workers."""
    for i in range(0, len(three_robot), 7):
        three_robot[i]  # the main process opens containers and starts decoder threads
    loader = make_dataloader(three_robot, batch_size=8, num_samples=32, num_workers=2, seed=0)
    assert sum(len(b["robot"]) for b in loader) == 32


class _CollectingTuples(TeamTupleDataset):
    """Runs the garbage collector in every fetch, as a busy worker eventually does."""

    def __getitem__(self, i: int):
        gc.collect()
        return super().__getitem__(i)


@pytest.mark.timeout(120, method="thread")  # a hang must end the run, not stall it
def test_workers_never_free_the_parents_decoder_garbage(toy_team):
    """A threaded decoder left as cyclic garbage before the workers fork used to hang them for ever
    (freeing it in a child waits for codec threads that only the parent has)."""
    import av

    mp4 = next(toy_team.rglob("*.mp4"))
    team = TeamDataset(toy_team)
    ds = _CollectingTuples(team, compute_team_stats(team), TupleConfig(horizon=4, image_hw=(32, 32)))

    class Cycle:
        pass

    gc.disable()  # keep the garbage uncollected in this process until the workers fork
    try:
        c = Cycle()
        c.me = c
        c.container = av.open(str(mp4))
        stream = c.container.streams.video[0]
        stream.thread_type = "AUTO"
        c.frames = list(c.container.decode(stream))
        del c, stream
        loader = make_dataloader(ds, batch_size=4, num_samples=16, num_workers=2)
        n = sum(len(b["robot"]) for b in loader)
    finally:
        gc.enable()
    assert n == 16
