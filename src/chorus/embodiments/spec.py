"""Embodiment specs: everything CHORUS derives per robot (layouts, rate, cameras, limits, identity token).

A spec is a frozen dataclass, so it can be stored with datasets and checkpoints as JSON and compared.
The same physical robot can have several *variants* (the paper's ARX is a 7-DoF arm on the basket task
and a 10-DoF mobile manipulator elsewhere); a variant is simply another spec with the same ``name``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from chorus.errors import EmbodimentError

#: Width of the padded action and state vectors shared by every robot (π0.5's cross-embodiment format).
MAX_DIM = 32

Representation = Literal["absolute", "delta"]
#: Groups of dimensions. ``gripper`` dims are resampled with nearest-neighbour, never interpolated.
DimGroup = Literal["base", "ee_pos", "ee_rot", "gripper", "joint", "other"]


@dataclass(frozen=True)
class Dim:
    """One named dimension of an action or state vector."""

    name: str  # e.g. "base_x"
    group: DimGroup  # what the dimension controls; decides resampling (gripper: nearest)
    low: float = -math.inf  # lower limit (SI units: m, rad, or [0, 1] for grippers); actions are clipped to it
    high: float = math.inf  # upper limit
    representation: Representation = "absolute"  # absolute target or delta from the current state
    unit: str = ""  # "m", "rad", "quat", "fraction" — for humans and plots


@dataclass(frozen=True)
class Camera:
    """A camera mounted on the robot (egocentric: it moves with the robot)."""

    name: str  # key in the dataset: observation.images.<name>
    height: int  # pixels
    width: int  # pixels
    slot: str = ""  # model image slot the camera fills ("top", "wrist", ...); defaults to the name

    @property
    def slot_name(self) -> str:
        return self.slot or self.name


@dataclass(frozen=True)
class EmbodimentSpec:
    """A robot as CHORUS sees it.

    >>> spec = EmbodimentSpec(name="toy", variant="arm", token="<Toy>", control_hz=10.0,
    ...     action=(Dim("x", "ee_pos", -1, 1), Dim("grip", "gripper", 0, 1)),
    ...     state=(Dim("x", "ee_pos"), Dim("grip", "gripper")), cameras=(Camera("top", 32, 32),))
    >>> spec.key, spec.action_dim, spec.clip_action([2.0, 0.5]).tolist()
    ('toy/arm', 2, [1.0, 0.5])
    """

    name: str  # robot family, e.g. "kinova"
    variant: str  # layout variant, e.g. "mobile" (11-DoF) or "arm" (8-DoF)
    token: str  # identity token that opens the robot's prompt, e.g. "<Kinova>"
    control_hz: float  # the robot's own control rate; its dataset's fps
    action: tuple[Dim, ...]  # action layout, in order
    state: tuple[Dim, ...]  # proprioceptive state layout, in order
    cameras: tuple[Camera, ...]  # egocentric cameras, in order
    description: str = ""  # one line for `chorus data info` and docs
    metadata: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)  # free-form extras

    def __post_init__(self) -> None:
        where = f"embodiment '{self.name}/{self.variant}'"
        if not self.name or "/" in self.name or not self.variant or "/" in self.variant:
            raise EmbodimentError(f"{where}: name and variant must be non-empty and contain no '/'")
        if not (self.token.startswith("<") and self.token.endswith(">")):
            raise EmbodimentError(f"{where}: token must look like '<Name>', got '{self.token}'")
        if not self.control_hz > 0:
            raise EmbodimentError(f"{where}: control_hz must be positive, got {self.control_hz}")
        for kind, dims in (("action", self.action), ("state", self.state)):
            if not dims:
                raise EmbodimentError(f"{where}: {kind} layout is empty")
            if len(dims) > MAX_DIM:
                raise EmbodimentError(f"{where}: {kind} has {len(dims)} dims, more than the {MAX_DIM} the model takes")
            names = [d.name for d in dims]
            if len(set(names)) != len(names):
                raise EmbodimentError(f"{where}: {kind} dim names repeat: {names}")
            for d in dims:
                if not d.low <= d.high:
                    raise EmbodimentError(f"{where}: {kind} dim '{d.name}' has low {d.low} > high {d.high}")
        if not self.cameras:
            raise EmbodimentError(f"{where}: needs at least one camera")
        cams = [c.name for c in self.cameras]
        if len(set(cams)) != len(cams):
            raise EmbodimentError(f"{where}: camera names repeat: {cams}")

    @property
    def key(self) -> str:
        """Registry key ``name/variant``."""
        return f"{self.name}/{self.variant}"

    @property
    def action_dim(self) -> int:
        return len(self.action)

    @property
    def state_dim(self) -> int:
        return len(self.state)

    @property
    def action_names(self) -> list[str]:
        return [d.name for d in self.action]

    @property
    def state_names(self) -> list[str]:
        return [d.name for d in self.state]

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def action_low(self) -> np.ndarray:
        return np.array([d.low for d in self.action], dtype=np.float64)

    @property
    def action_high(self) -> np.ndarray:
        return np.array([d.high for d in self.action], dtype=np.float64)

    @property
    def gripper_action_mask(self) -> np.ndarray:
        """(action_dim,) bool: dims that are grippers (resampled by nearest neighbour)."""
        return np.array([d.group == "gripper" for d in self.action], dtype=bool)

    def clip_action(self, action: np.ndarray | list[float]) -> np.ndarray:
        """Clip an action (..., action_dim) to the limits, as a robot does before executing it."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape[-1] != self.action_dim:
            raise EmbodimentError(f"{self.key}: action has {a.shape[-1]} dims, expected {self.action_dim}")
        return np.clip(a, self.action_low, self.action_high)

    def with_cameras(self, *cameras: Camera) -> EmbodimentSpec:
        """The same robot with other cameras (a simulator's resolution, a robot without a rear view)."""
        return dataclasses.replace(self, cameras=tuple(cameras))

    def to_json(self) -> dict[str, Any]:
        """A JSON-safe dict (infinite limits become null)."""

        def dim(d: Dim) -> dict[str, Any]:
            out = dataclasses.asdict(d)
            out["low"] = None if math.isinf(d.low) else d.low
            out["high"] = None if math.isinf(d.high) else d.high
            return out

        return {
            "name": self.name,
            "variant": self.variant,
            "token": self.token,
            "control_hz": self.control_hz,
            "action": [dim(d) for d in self.action],
            "state": [dim(d) for d in self.state],
            "cameras": [dataclasses.asdict(c) for c in self.cameras],
            "description": self.description,
            "metadata": dict(self.metadata),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> EmbodimentSpec:
        def dim(d: dict[str, Any]) -> Dim:
            low = -math.inf if d.get("low") is None else float(d["low"])
            high = math.inf if d.get("high") is None else float(d["high"])
            return Dim(d["name"], d["group"], low, high, d.get("representation", "absolute"), d.get("unit", ""))

        try:
            return cls(
                name=obj["name"],
                variant=obj["variant"],
                token=obj["token"],
                control_hz=float(obj["control_hz"]),
                action=tuple(dim(d) for d in obj["action"]),
                state=tuple(dim(d) for d in obj["state"]),
                cameras=tuple(
                    Camera(c["name"], int(c["height"]), int(c["width"]), c.get("slot", "")) for c in obj["cameras"]
                ),
                description=obj.get("description", ""),
                metadata=dict(obj.get("metadata", {})),
            )
        except (KeyError, TypeError) as e:
            raise EmbodimentError(f"embodiment JSON is missing or has a malformed field: {e}") from None
