import math

import numpy as np
import pytest

from chorus.embodiments import (
    MAX_DIM,
    Camera,
    Dim,
    EmbodimentSpec,
    get_embodiment,
    list_embodiments,
    register_embodiment,
)
from chorus.errors import EmbodimentError


def test_shipped_robots_mirror_the_paper():
    expected = {  # Appendix B: layouts and control rates per task variant
        "kinova/mobile": (11, 15.0),
        "kinova/arm": (8, 10.0),
        "arx/mobile": (10, 10.0),
        "arx/arm": (7, 10.0),
        "yam/mobile": (10, 30.0),
        "yam/arm": (7, 30.0),
    }
    got = {s.key: (s.action_dim, s.control_hz) for s in list_embodiments() if s.key in expected}
    assert got == expected
    kinova = get_embodiment("kinova")
    assert kinova.key == "kinova/mobile"
    assert kinova.token == "<Kinova>"
    assert [d.group for d in kinova.action] == ["base"] * 3 + ["ee_pos"] * 3 + ["ee_rot"] * 4 + ["gripper"]
    assert kinova.camera_names == ["top", "wrist"]
    assert get_embodiment("arx").token == "<ARX>"
    assert get_embodiment("yam/arm").gripper_action_mask.tolist() == [False] * 6 + [True]


def test_clip_action_uses_limits():
    spec = get_embodiment("kinova/arm")
    a = np.zeros(8)
    a[0], a[-1] = 5.0, -3.0
    clipped = spec.clip_action(a)
    assert clipped[0] == 1.0
    assert clipped[-1] == 0.0
    with pytest.raises(EmbodimentError, match="expected 8"):
        spec.clip_action(np.zeros(7))


def _toy(n_action=2, **kw):
    base = {
        "name": "toy",
        "variant": "v",
        "token": "<Toy>",
        "control_hz": 20.0,
        "action": tuple(Dim(f"a{i}", "joint", -1, 1) for i in range(n_action)),
        "state": (Dim("s", "joint"),),
        "cameras": (Camera("top", 8, 8),),
    }
    base.update(kw)
    return EmbodimentSpec(**base)


def test_user_registration_in_a_few_lines_and_json_round_trip():
    spec = register_embodiment(_toy(variant="user"), overwrite=True)
    assert get_embodiment("toy/user") is spec
    again = EmbodimentSpec.from_json(spec.to_json())
    assert again == spec
    inf_spec = _toy(variant="inf")
    assert math.isinf(EmbodimentSpec.from_json(inf_spec.to_json()).state[0].low)


def test_registering_a_different_layout_under_a_taken_key_is_refused():
    register_embodiment(_toy(variant="taken"), overwrite=True)
    with pytest.raises(EmbodimentError, match="already registered"):
        register_embodiment(_toy(variant="taken", control_hz=5.0))


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"n_action": MAX_DIM + 1}, "more than the 32"),
        ({"token": "Toy"}, "token"),
        ({"control_hz": 0.0}, "control_hz"),
        ({"cameras": ()}, "camera"),
        ({"name": "a/b"}, "no '/'"),
    ],
)
def test_invalid_specs_are_rejected(kw, msg):
    with pytest.raises(EmbodimentError, match=msg):
        _toy(**kw)


def test_unknown_embodiment_suggests_the_closest():
    with pytest.raises(EmbodimentError, match="did you mean 'kinova/mobile'"):
        get_embodiment("kinnova/mobile")


def test_variants_swap_cameras_without_touching_layouts():
    spec = get_embodiment("yam/mobile")
    small = spec.with_cameras(Camera("top", 32, 32))
    assert small.camera_names == ["top"]
    assert small.action == spec.action
    assert small != spec
