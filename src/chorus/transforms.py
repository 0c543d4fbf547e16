"""The per-robot transform pipeline shared by training and serving.

Inputs go ``repack (cameras -> image slots) -> delta actions -> normalise -> pad to 32``; outputs go
back ``unpad -> unnormalise -> absolute actions -> clip to the embodiment's limits``. The model only
ever sees the padded, normalised, slot-keyed form; nothing robot-specific crosses into it.

Delta actions (``delta_groups``, as openpi's ``DeltaActions``): the action dims of those groups are
trained as offsets from the robot's current state, ``a[t+k] - s[t]`` over the whole chunk, and turned
back into absolute targets with the state the query was made from. A base's odometry target (0 m at
the start, 1.8 m after a carry) becomes "where to go from here", which the robot's own cameras show.
A group may name one embodiment (``"yam/mobile:base"``): the others keep that group absolute.

>>> import numpy as np
>>> from chorus.normstats import ArrayStats, RobotStats
>>> from chorus.embodiments import get_embodiment
>>> spec = get_embodiment("kinova/arm")
>>> x = np.random.default_rng(0).normal(size=(100, 8))
>>> p = RobotPipeline(spec, RobotStats(ArrayStats.compute(x), ArrayStats.compute(x)), slots=("top", "wrist"),
...                   image_hw=(16, 16))
>>> out = p.inputs({"state": x[0], "actions": x[:4], "images": {}})
>>> out["state"].shape, out["actions"].shape, int(out["action_dim_mask"].sum())
((32,), (4, 32), 8)
>>> bool(np.allclose(p.outputs(out["actions"], clip=False), x[:4], atol=1e-5))
True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from chorus.embodiments import MAX_DIM, EmbodimentSpec
from chorus.errors import ChorusError
from chorus.normstats import ArrayStats, RobotStats

NormMode = Literal["quantile", "zscore"]
#: Below this spread (half the q01..q99 range, or the std) a dimension counts as constant and is only
#: shifted, never scaled: dividing by ~0 is what blows up constant grippers in quantile normalisation.
MIN_SCALE = 1e-4


def _center_spread(stats: ArrayStats, mode: NormMode) -> tuple[np.ndarray, np.ndarray]:
    if mode == "quantile":
        return (stats.q99 + stats.q01) / 2.0, (stats.q99 - stats.q01) / 2.0
    if mode == "zscore":
        return stats.mean.copy(), stats.std.copy()
    raise ChorusError(f"unknown normalisation mode '{mode}' (use 'quantile' or 'zscore')")


def constant_dims(stats: ArrayStats, mode: NormMode = "quantile", min_spread: float = MIN_SCALE) -> np.ndarray:
    """(D,) bool: dimensions too constant to scale, which normalisation only shifts."""
    return _center_spread(stats, mode)[1] < min_spread


@dataclass(frozen=True)
class Normalizer:
    """Maps a robot's raw vectors to ~[-1, 1] (quantile, π0.5's convention) or to z-scores, and back.

    quantile: y = 2 (x - q01) / (q99 - q01) - 1; zscore: y = (x - mean) / std. Constant dimensions are
    shifted by their centre and left unscaled, so they stay finite and invertible (``constant`` marks
    them; ``RobotPipeline`` holds the delta ones still on the way out).
    """

    center: np.ndarray  # (D,) float64
    scale: np.ndarray  # (D,) float64, never below min_spread
    constant: np.ndarray  # (D,) bool: the dims whose spread was below min_spread

    @classmethod
    def from_stats(cls, stats: ArrayStats, mode: NormMode = "quantile", min_spread: float = MIN_SCALE) -> Normalizer:
        """``min_spread``: dims whose spread (in the data's own units) is below it count as constant.
        Raising it keeps per-frame jitter on dims that should be constant (a few tenths of a millimetre or
        milliradian) from being blown up to unit size; the precision given up is at most ``min_spread``."""
        if not min_spread > 0:
            raise ChorusError(f"min_spread must be > 0, got {min_spread}")
        center, spread = _center_spread(stats, mode)
        constant = spread < min_spread
        scale = np.where(constant, 1.0, spread)
        return cls(center.astype(np.float64), scale.astype(np.float64), constant)

    @property
    def dim(self) -> int:
        return len(self.center)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float64) - self.center) / self.scale).astype(np.float32)

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        return (np.asarray(y, np.float64) * self.scale + self.center).astype(np.float32)


def pad_dims(x: np.ndarray, width: int = MAX_DIM) -> tuple[np.ndarray, np.ndarray]:
    """Zero-pad the last axis to ``width``; returns (padded, dim_mask (width,) bool: True = real dim)."""
    x = np.asarray(x, np.float32)
    d = x.shape[-1]
    if d > width:
        raise ChorusError(f"vector has {d} dims, more than the {width} the model takes")
    out = np.zeros((*x.shape[:-1], width), np.float32)
    out[..., :d] = x
    mask = np.zeros(width, bool)
    mask[:d] = True
    return out, mask


def resize_image(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (h, w, 3) uint8, antialiased bilinear; a no-op when sizes match."""
    if img.shape[:2] == tuple(hw):
        return img
    t = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()  # (1, 3, H, W)
    t = F.interpolate(t, size=hw, mode="bilinear", antialias=True, align_corners=False)
    return t[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def split_delta_group(entry: str) -> tuple[str, str]:
    """``"yam/mobile:base"`` -> (``"yam/mobile"``, ``"base"``); a plain ``"base"`` -> (``""``, ``"base"``)."""
    key, _, group = entry.rpartition(":")
    return key, group


def groups_of(spec: EmbodimentSpec, groups: tuple[str, ...]) -> tuple[str, ...]:
    """The entries of ``groups`` that apply to ``spec``: a plain group (``"base"``) applies to every robot, a
    qualified one (``"yam/mobile:base"``) to robots of that embodiment only.

    >>> from chorus.embodiments import get_embodiment
    >>> groups_of(get_embodiment("kinova/mobile"), ("yam/mobile:base", "ee_pos"))
    ('ee_pos',)
    """
    return tuple(group for key, group in map(split_delta_group, groups) if key in ("", spec.key))


def delta_indices(spec: EmbodimentSpec, groups: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Action dims of ``groups`` (see :func:`groups_of`) and the state dims of the same names:
    ((k,) action idx, (k,) state idx).

    A delta dim needs a state dim of its name to be relative to; an embodiment without one is an error.
    """
    groups = groups_of(spec, groups)
    if not groups:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    state_of = {n: i for i, n in enumerate(spec.state_names)}
    a_idx, s_idx = [], []
    for i, d in enumerate(spec.action):
        if d.group not in groups:
            continue
        if d.name not in state_of:
            raise ChorusError(
                f"'{spec.key}': action dim '{d.name}' is in delta group '{d.group}' but the state has no dim of "
                f"that name to be relative to (state: {spec.state_names})"
            )
        a_idx.append(i)
        s_idx.append(state_of[d.name])
    return np.asarray(a_idx, np.int64), np.asarray(s_idx, np.int64)


def _wrap_angles(x: np.ndarray, is_angle: np.ndarray) -> np.ndarray:
    """Wrap the columns flagged in ``is_angle`` (unit 'rad') to [-pi, pi): a heading's delta is the short way."""
    if not is_angle.any():
        return x
    out = np.array(x, np.float64)
    out[..., is_angle] = (out[..., is_angle] + np.pi) % (2 * np.pi) - np.pi
    return out


class DeltaActions:
    """Absolute targets <-> offsets from the current state, for one robot's delta dims."""

    def __init__(self, spec: EmbodimentSpec, groups: tuple[str, ...]) -> None:
        self.groups = tuple(groups)
        self.action_idx, self.state_idx = delta_indices(spec, self.groups)
        self.is_angle = np.array([spec.action[i].unit == "rad" for i in self.action_idx], bool)

    def __bool__(self) -> bool:
        return len(self.action_idx) > 0

    def to_delta(self, actions: np.ndarray, state: np.ndarray) -> np.ndarray:
        """actions (..., action_dim) absolute, state (..., state_dim) broadcastable to them -> actions with
        the delta dims relative to the state."""
        out = np.array(actions, np.float64)
        if self:
            d = out[..., self.action_idx] - np.asarray(state, np.float64)[..., self.state_idx]
            out[..., self.action_idx] = _wrap_angles(d, self.is_angle)
        return out

    def to_absolute(self, actions: np.ndarray, state: np.ndarray) -> np.ndarray:
        out = np.array(actions, np.float64)
        if self:
            a = out[..., self.action_idx] + np.asarray(state, np.float64)[..., self.state_idx]
            out[..., self.action_idx] = _wrap_angles(a, self.is_angle)
        return out


def team_slots(specs: list[EmbodimentSpec]) -> tuple[str, ...]:
    """Image slots of a team: every robot's camera slots, in order of first appearance."""
    slots: list[str] = []
    for s in specs:
        for c in s.cameras:
            if c.slot_name not in slots:
                slots.append(c.slot_name)
    return tuple(slots)


class RobotPipeline:
    """One robot's transforms, built identically for training (from the dataset) and serving (from a checkpoint)."""

    def __init__(
        self,
        spec: EmbodimentSpec,
        stats: RobotStats,
        *,
        slots: tuple[str, ...],
        image_hw: tuple[int, int],
        norm_mode: NormMode = "quantile",
        delta_groups: tuple[str, ...] = (),
        min_spread: float = MIN_SCALE,
        blind: bool = False,
    ) -> None:
        """``stats``: the action stats must describe what the model sees, i.e. the deltas of delta dims
        (:func:`chorus.data.stats.delta_action_stats`). ``blind``: every camera slot absent whatever images
        arrive (the policy sees no pixels)."""
        if stats.state.dim != spec.state_dim or stats.action.dim != spec.action_dim:
            raise ChorusError(
                f"norm stats for '{spec.key}' have state/action dims {stats.state.dim}/"
                f"{stats.action.dim}, the embodiment has {spec.state_dim}/{spec.action_dim}; "
                "recompute them with `chorus data stats`"
            )
        missing = [c.slot_name for c in spec.cameras if c.slot_name not in slots]
        if missing:
            raise ChorusError(f"'{spec.key}' cameras fill slots {missing} that are not among {list(slots)}")
        self.spec = spec
        self.slots = tuple(slots)
        self.image_hw = tuple(image_hw)
        self.state_norm = Normalizer.from_stats(stats.state, norm_mode, min_spread)
        self.action_norm = Normalizer.from_stats(stats.action, norm_mode, min_spread)
        self.delta = DeltaActions(spec, delta_groups)
        #: (action_dim,) bool: delta dims whose offsets never varied in the data (a base that never drove).
        #: Their offset comes out as the data's, whatever the model put there: a model's error on an offset
        #: adds up tick after tick (the servo follows each new target), and a never-driven base crept
        #: 0.5-15 cm over an episode. Absolute constant dims are left to the model: holding a YAM's hand
        #: rotation exactly at its constant cut its handover pick from 4/20 to 0/20 (docs/data.md).
        self.held_offsets = np.zeros(spec.action_dim, bool)
        self.held_offsets[self.delta.action_idx] = True
        self.held_offsets &= self.action_norm.constant
        self._slot_of = {c.name: c.slot_name for c in spec.cameras}
        self.blind = blind

    def inputs(self, raw: dict[str, Any]) -> dict[str, Any]:
        """raw: ``state`` (state_dim,), ``images`` {camera: (H, W, 3) uint8}, optional ``actions`` (H, action_dim)."""
        out: dict[str, Any] = {}
        out["state"], out["state_dim_mask"] = pad_dims(self.state_norm.normalize(raw["state"]))
        if "actions" in raw:
            out["actions"] = self.action_inputs(raw["actions"], raw["state"])
        out["action_dim_mask"] = pad_dims(np.zeros(self.spec.action_dim))[1]
        h, w = self.image_hw
        images, masks = {}, {}
        for slot in self.slots:
            images[slot] = np.zeros((h, w, 3), np.uint8)
            masks[slot] = False
        for cam, img in ({} if self.blind else raw["images"]).items():
            slot = self._slot_of[cam]
            images[slot] = resize_image(img, (h, w))
            masks[slot] = True
        out["images"], out["image_masks"] = images, masks
        return out

    def action_inputs(self, actions: np.ndarray, state: np.ndarray) -> np.ndarray:
        """(L, action_dim) absolute actions in the robot's units -> (L, 32) as the model predicts them
        (deltas from ``state`` where the model predicts deltas, normalised, padded): the inverse of
        :meth:`outputs` up to its clipping."""
        return pad_dims(self.action_norm.normalize(self.delta.to_delta(np.asarray(actions), state)))[0]

    def outputs(self, actions: np.ndarray, state: np.ndarray | None = None, *, clip: bool = True) -> np.ndarray:
        """Model actions (..., 32) normalised -> (..., action_dim) absolute, in the robot's own units
        (clipped to limits). ``state``: the raw (state_dim,) state the query was made from (needed with
        delta actions)."""
        a = self.action_norm.unnormalize(np.asarray(actions)[..., : self.spec.action_dim])
        if self.delta:
            if state is None:
                raise ChorusError(f"'{self.spec.key}' predicts delta actions: outputs() needs the query's state")
            a = np.where(self.held_offsets, self.action_norm.center, a)
            a = self.delta.to_absolute(a, state).astype(np.float32)
        return self.spec.clip_action(a).astype(np.float32) if clip else a
