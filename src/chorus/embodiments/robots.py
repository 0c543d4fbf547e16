"""Specs that mirror the paper's TidyBot++ robots (Kinova, ARX, YAM) and their per-task variants.

Action layouts follow TidyBot++'s absolute targets: holonomic base pose (x, y, θ) in the odometry
frame, end-effector position in the arm base frame, orientation, and gripper opening in [0, 1].
The Kinova commands a quaternion (4 dims); ARX and YAM command three rotation angles. Hence the
paper's counts: Kinova 11 (3 + 3 + 4 + 1) or 8 without base, ARX/YAM 10 (3 + 3 + 3 + 1) or 7.
Control rates are those of Appendix B: 10 Hz on the basket task, Kinova 15 Hz and YAM 30 Hz elsewhere.
Cameras are the paper's two egocentric views per robot: a top (head) view and a wrist view.
"""

from __future__ import annotations

import math

from chorus.embodiments.registry import register_embodiment
from chorus.embodiments.spec import Camera, Dim, EmbodimentSpec

_BASE = (
    Dim("base_x", "base", -10.0, 10.0, unit="m"),
    Dim("base_y", "base", -10.0, 10.0, unit="m"),
    Dim("base_theta", "base", -math.pi, math.pi, unit="rad"),
)
_EE_POS = (
    Dim("ee_x", "ee_pos", -1.0, 1.0, unit="m"),
    Dim("ee_y", "ee_pos", -1.0, 1.0, unit="m"),
    Dim("ee_z", "ee_pos", -0.8, 1.5, unit="m"),  # mounts sit ~0.6 m up: down to the floor
)
_EE_QUAT = tuple(Dim(f"ee_q{c}", "ee_rot", -1.0, 1.0, unit="quat") for c in "xyzw")
_EE_EULER = tuple(Dim(f"ee_{c}", "ee_rot", -math.pi, math.pi, unit="rad") for c in ("roll", "pitch", "yaw"))
_GRIPPER = (Dim("gripper", "gripper", 0.0, 1.0, unit="fraction"),)

#: The real robots' camera resolution (height, width); simulators register their own with ``with_cameras``.
REAL_CAMERA_HW = (480, 640)


def _cams(*names: str) -> tuple[Camera, ...]:
    h, w = REAL_CAMERA_HW
    return tuple(Camera(n, h, w) for n in names)


def _spec(name: str, variant: str, token: str, hz: float, dims: tuple[Dim, ...], description: str) -> EmbodimentSpec:
    # State mirrors the commanded quantities (measured pose and gripper) without limits.
    state = tuple(Dim(d.name, d.group, unit=d.unit) for d in dims)
    return EmbodimentSpec(name, variant, token, hz, dims, state, _cams("top", "wrist"), description)


KINOVA_MOBILE = _spec(
    "kinova",
    "mobile",
    "<Kinova>",
    15.0,
    _BASE + _EE_POS + _EE_QUAT + _GRIPPER,
    "Kinova Gen3 on a TidyBot++ base, 11-DoF (tape measure, handover, three-robot)",
)
KINOVA_ARM = _spec(
    "kinova", "arm", "<Kinova>", 10.0, _EE_POS + _EE_QUAT + _GRIPPER, "Kinova Gen3 arm, base fixed, 8-DoF (basket lift)"
)
ARX_MOBILE = _spec(
    "arx", "mobile", "<ARX>", 10.0, _BASE + _EE_POS + _EE_EULER + _GRIPPER, "ARX arm on a TidyBot++ base, 10-DoF"
)
ARX_ARM = _spec("arx", "arm", "<ARX>", 10.0, _EE_POS + _EE_EULER + _GRIPPER, "ARX arm, base fixed, 7-DoF (basket lift)")
YAM_MOBILE = _spec(
    "yam",
    "mobile",
    "<YAM>",
    30.0,
    _BASE + _EE_POS + _EE_EULER + _GRIPPER,
    "YAM arm on a TidyBot++ base, 10-DoF (three-robot transport)",
)
YAM_ARM = _spec(
    "yam", "arm", "<YAM>", 30.0, _EE_POS + _EE_EULER + _GRIPPER, "YAM arm, base fixed, 7-DoF (tape measure, handover)"
)

for _s, _default in (
    (KINOVA_MOBILE, True),
    (KINOVA_ARM, False),
    (ARX_MOBILE, True),
    (ARX_ARM, False),
    (YAM_MOBILE, True),
    (YAM_ARM, False),
):
    register_embodiment(_s, default=_default)
