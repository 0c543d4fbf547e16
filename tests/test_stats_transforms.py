import numpy as np
import pytest

from chorus.data.stats import ArrayStats, RobotStats, compute_team_stats, load_stats, save_stats
from chorus.data.team import TeamDataset
from chorus.embodiments import get_embodiment
from chorus.errors import ChorusError, DataError
from chorus.transforms import MIN_SCALE, Normalizer, RobotPipeline, pad_dims, resize_image, team_slots


def _x(n=500, d=5, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)) * [1, 10, 0.1, 3, 1] + [0, 5, -2, 0, 1]
    x[:, 4] = 1.0  # a constant gripper
    return x


def test_stats_are_exact():
    x = _x()
    s = ArrayStats.compute(x)
    assert np.array_equal(s.mean, x.mean(0))
    assert np.array_equal(s.q01, np.quantile(x, 0.01, axis=0))
    assert s.count == 500


def test_stats_json_round_trip_is_bit_exact(tmp_path):
    stats = {"r": RobotStats(ArrayStats.compute(_x()), ArrayStats.compute(_x(seed=1)))}
    save_stats(tmp_path / "s.json", stats)
    back = load_stats(tmp_path / "s.json")
    assert back["r"] == stats["r"]
    assert back["r"].state.q99.tobytes() == stats["r"].state.q99.tobytes()


@pytest.mark.parametrize("mode", ["quantile", "zscore"])
def test_normalise_round_trip(mode):
    x = _x()
    n = Normalizer.from_stats(ArrayStats.compute(x), mode)
    y = n.normalize(x)
    assert np.allclose(n.unnormalize(y), x, rtol=1e-6, atol=1e-5)
    assert np.all(np.isfinite(y))


def test_quantile_normalisation_maps_q01_q99_to_minus_one_one():
    x = _x()
    s = ArrayStats.compute(x)
    n = Normalizer.from_stats(s, "quantile")
    assert np.allclose(n.normalize(s.q01)[:4], -1, atol=1e-6)
    assert np.allclose(n.normalize(s.q99)[:4], 1, atol=1e-6)
    inside = n.normalize(x)[:, :4]
    assert np.mean(np.abs(inside) <= 1.0) > 0.97


@pytest.mark.parametrize("mode", ["quantile", "zscore"])
def test_constant_dimensions_do_not_blow_up(mode):
    x = _x()
    n = Normalizer.from_stats(ArrayStats.compute(x), mode)
    assert n.scale[4] == 1.0
    # A value a hair off the constant (what a real gripper reports) stays a hair off, not ~1e6.
    probe = x[0].copy()
    probe[4] = 1.0 + 1e-3
    assert abs(n.normalize(probe)[4]) < 1e-2
    assert n.unnormalize(n.normalize(probe))[4] == pytest.approx(1.0 + 1e-3, abs=1e-6)  # absolute: passed through
    assert np.all(n.scale >= MIN_SCALE) and n.constant.tolist() == [False] * 4 + [True]


def test_a_higher_min_spread_keeps_jitter_on_a_constant_dim_small():
    rng = np.random.default_rng(0)
    x = _x()
    x[:, 3] = 0.5 + rng.normal(0, 3e-4, len(x))  # a wrist roll that should be constant, 0.3 mrad of noise
    default = Normalizer.from_stats(ArrayStats.compute(x))
    assert np.abs(default.normalize(x)[:, 3]).max() > 0.9  # the jitter, scaled up to unit size
    floor = Normalizer.from_stats(ArrayStats.compute(x), min_spread=1e-3)
    assert np.abs(floor.normalize(x)[:, 3]).max() < 2e-3  # only shifted
    assert np.array_equal(floor.scale[:3], default.scale[:3])  # dims with a real spread are unchanged
    np.testing.assert_allclose(floor.unnormalize(floor.normalize(x)), x, atol=1e-6)
    with pytest.raises(ChorusError, match="min_spread"):
        Normalizer.from_stats(ArrayStats.compute(x), min_spread=0.0)


def test_pad_and_unpad():
    x = np.arange(14, dtype=np.float32).reshape(2, 7)
    p, m = pad_dims(x)
    assert p.shape == (2, 32)
    assert np.array_equal(p[:, :7], x)
    assert m.sum() == 7
    with pytest.raises(ChorusError, match="more than the 32"):
        pad_dims(np.zeros(33))


def test_pipeline_outputs_clip_to_limits_and_fill_absent_slots():
    spec = get_embodiment("kinova/arm")
    x = np.random.default_rng(0).normal(size=(200, 8))
    stats = RobotStats(ArrayStats.compute(x), ArrayStats.compute(x))
    p = RobotPipeline(spec, stats, slots=("top", "wrist", "rear"), image_hw=(8, 8))
    out = p.inputs({"state": x[0], "actions": x[:3], "images": {"top": np.full((16, 16, 3), 200, np.uint8)}})
    assert out["image_masks"] == {"top": True, "wrist": False, "rear": False}
    assert out["images"]["top"].shape == (8, 8, 3)
    assert np.all(out["images"]["rear"] == 0)
    huge = np.full((1, 32), 1e3, np.float32)
    clipped = p.outputs(huge)
    assert np.all(clipped <= spec.action_high)


def test_pipeline_rejects_stats_of_another_layout():
    x = np.zeros((10, 7))
    with pytest.raises(ChorusError, match="recompute them"):
        RobotPipeline(
            get_embodiment("kinova/arm"),
            RobotStats(ArrayStats.compute(x), ArrayStats.compute(x)),
            slots=("top", "wrist"),
            image_hw=(8, 8),
        )


def test_resize_keeps_uint8_and_colour():
    img = np.zeros((32, 32, 3), np.uint8)
    img[..., 2] = 255
    small = resize_image(img, (8, 8))
    assert small.dtype == np.uint8
    assert small.shape == (8, 8, 3)
    assert np.all(small[..., 2] == 255)


def test_team_slots_union_in_order():
    specs = [get_embodiment("kinova/mobile"), get_embodiment("yam/arm")]
    assert team_slots(specs) == ("top", "wrist")


def test_team_stats_are_per_robot(toy_team):
    team = TeamDataset(toy_team)
    stats = compute_team_stats(team)
    assert stats["kinova"].action.dim == 11
    assert stats["yam"].action.dim == 7
    assert stats["yam"].action.count == team.num_frames("yam")


def test_missing_stats_file_names_the_command(tmp_path):
    with pytest.raises(DataError, match="chorus data stats"):
        load_stats(tmp_path / "nope.json")


# ------------------------------------------------------------------------------------ delta actions
def _mobile_stats(spec, n=300, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, spec.state_dim))
    a = s + rng.normal(scale=0.01, size=(n, spec.action_dim))
    return RobotStats(ArrayStats.compute(s), ArrayStats.compute(a))


def test_delta_actions_are_relative_to_the_state_and_come_back_absolute():
    spec = get_embodiment("kinova/mobile")  # base (3) + ee_pos (3) + quat (4) + gripper
    p = RobotPipeline(
        spec, _mobile_stats(spec), slots=("top", "wrist"), image_hw=(8, 8), delta_groups=("base", "ee_pos")
    )
    state = np.arange(11, dtype=np.float64) / 10 + 0.5
    actions = np.tile(state, (4, 1)) + np.linspace(0, 0.03, 4)[:, None]
    out = p.inputs({"state": state, "actions": actions, "images": {}})
    raw = p.action_norm.unnormalize(out["actions"][:, :11])
    assert np.allclose(raw[:, :6], np.linspace(0, 0.03, 4)[:, None], atol=1e-5)  # base + ee: offsets
    assert np.allclose(raw[:, 6:], actions[:, 6:], atol=1e-5)  # rotation and gripper stay absolute
    back = p.outputs(out["actions"], state, clip=False)
    assert np.allclose(back, actions, atol=1e-5)
    with pytest.raises(ChorusError, match="needs the query's state"):
        p.outputs(out["actions"])


def test_a_delta_group_can_name_one_embodiment():
    """'yam/mobile:base': the YAM's base targets become offsets, the Kinova's stay absolute (the same
    pipeline code builds both robots of a team from one config)."""
    ramp = np.linspace(0, 0.03, 4)[:, None]
    base_seen = {}
    for key in ("yam/mobile", "kinova/mobile"):
        spec = get_embodiment(key)
        state = np.full(spec.state_dim, 0.4)
        actions = np.tile(state, (4, 1)) + ramp
        p = RobotPipeline(
            spec, _mobile_stats(spec), slots=("top", "wrist"), image_hw=(8, 8), delta_groups=("yam/mobile:base",)
        )
        model_actions = p.inputs({"state": state, "actions": actions, "images": {}})["actions"]
        base = [i for i, d in enumerate(spec.action) if d.group == "base"]
        base_seen[key] = p.action_norm.unnormalize(model_actions[:, : spec.action_dim])[:, base]
        assert np.allclose(p.outputs(model_actions, state, clip=False), actions, atol=1e-5)  # round trip
    assert np.allclose(base_seen["yam/mobile"], ramp, atol=1e-5)  # offsets from the state
    assert np.allclose(base_seen["kinova/mobile"], 0.4 + ramp, atol=1e-5)  # absolute targets


def test_a_base_that_never_drove_holds_still_whatever_the_model_says():
    """Delta base targets that are always 0 in the data: a model's error there must not become a drive
    (it would add up tick after tick, the base servo following each new target)."""
    spec = get_embodiment("kinova/mobile")
    stats = _mobile_stats(spec)
    offsets = np.random.default_rng(1).normal(size=(300, spec.action_dim))
    offsets[:, :3] = 0.0  # the base's offsets from its measured pose: it never drove
    p = RobotPipeline(
        spec,
        RobotStats(stats.state, ArrayStats.compute(offsets)),
        slots=("top", "wrist"),
        image_hw=(8, 8),
        delta_groups=("base",),
    )
    state = np.arange(11, dtype=np.float64) / 10 + 0.5
    noisy = np.full((4, 32), 0.0, np.float32)
    noisy[:, :3] = 0.04  # the model's error on the base offsets, in normalised units
    back = p.outputs(noisy, state, clip=False)
    assert np.array_equal(back[:, :3], np.tile(state[:3], (4, 1)).astype(np.float32))  # the base stays put
    assert p.held_offsets.tolist() == [True] * 3 + [False] * 8
    # Without delta actions nothing is held: a constant absolute dim is the model's to set.
    offsets[:, 10] = 1.0  # a gripper always closed
    absolute = RobotPipeline(
        spec, RobotStats(stats.state, ArrayStats.compute(offsets)), slots=("top", "wrist"), image_hw=(8, 8)
    )
    noisy[:, 10] = 0.05
    assert not absolute.held_offsets.any()
    assert absolute.outputs(noisy, clip=False)[:, 10] == pytest.approx(1.05, abs=1e-6)


def test_delta_heading_takes_the_short_way_round():
    from chorus.transforms import DeltaActions

    d = DeltaActions(get_embodiment("kinova/mobile"), ("base",))
    state = np.zeros(11)
    state[2] = 3.1
    a = np.zeros((1, 11))
    a[0, 2] = -3.1  # 0.083 rad further on, across +-pi
    rel = d.to_delta(a, state)
    assert rel[0, 2] == pytest.approx(2 * np.pi - 6.2)
    assert d.to_absolute(rel, state)[0, 2] == pytest.approx(-3.1)


def test_delta_stats_describe_chunk_offsets(toy_team):
    from chorus.data.stats import delta_action_stats

    team = TeamDataset(toy_team)
    raw = compute_team_stats(team)
    stats = delta_action_stats(team, raw, ("ee_pos",), horizon=4)
    for r in team.robots:
        e = r.dataset.episode(team.episodes_of(r.name)[0])
        idx = [i for i, d in enumerate(r.spec.action) if d.group == "ee_pos"]
        assert stats[r.name].state == raw[r.name].state
        off = e.action[1:4, idx] - e.state[0, idx]  # offsets of frame 0's chunk lie inside the stats
        assert np.all(off >= stats[r.name].action.min[idx] - 1e-9) and np.all(off <= stats[r.name].action.max[idx])
        other = [i for i in range(r.spec.action_dim) if i not in idx]
        assert np.array_equal(stats[r.name].action.min[other], raw[r.name].action.min[other])
        # offsets spread less than the absolute targets, which cross the workspace
        assert stats[r.name].action.std[idx].sum() < 0.5 * raw[r.name].action.std[idx].sum()


def test_delta_group_without_a_matching_state_dim_is_refused():
    from chorus.embodiments.spec import Camera, Dim, EmbodimentSpec

    spec = EmbodimentSpec(
        "odd", "v", "<Odd>", 10.0, (Dim("x", "ee_pos"),), (Dim("y", "ee_pos"),), (Camera("top", 8, 8),)
    )
    with pytest.raises(ChorusError, match="no dim of that name"):
        RobotPipeline(spec, _mobile_stats(spec), slots=("top",), image_hw=(8, 8), delta_groups=("ee_pos",))
