"""The centralized view of a team (for the centralized baseline, paper Appendix C).

A centralized policy sees every robot's observation at once and predicts the joint team action at one
shared control rate. Robots run at different rates, so their streams are resampled onto a common clock:

- ``downsample``: the team rate is the slowest robot's; faster robots are subsampled;
- ``upsample``: the team rate is the fastest robot's; slower robots are filled in.

Observations (images, state) take the robot's latest frame at or before each tick. Actions of continuous
dimensions are either held (latest at or before the tick) or linearly interpolated; gripper dimensions
always take the nearest action, never a blend of open and closed.
Streams are aligned with the manifest's per-episode start times; ticks run over the window every robot covers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from chorus.data.stats import RobotStats
from chorus.data.team import TeamDataset
from chorus.data.tuples import EpisodeFrames, FrameSource
from chorus.embodiments import MAX_DIM
from chorus.errors import ChorusError
from chorus.transforms import Normalizer, NormMode, pad_dims, resize_image

RateMode = Literal["downsample", "upsample"]
Interp = Literal["hold", "linear"]


@dataclass(frozen=True)
class CentralizedConfig:
    rate: RateMode = "downsample"  # common rate: the slowest robot's (downsample) or the fastest's (upsample)
    interpolation: Interp = "hold"  # continuous action dims between a robot's own steps: hold or linear
    horizon: int = 50  # joint action chunk length, in common-rate steps
    image_hw: tuple[int, int] = (224, 224)  # every camera of every robot is resized to this
    norm_mode: NormMode = "quantile"


def resample_positions(local_t: np.ndarray, fps: float, length: int) -> np.ndarray:
    """Fractional frame positions of times ``local_t`` (s from the robot's stream start), clamped to the stream."""
    return np.clip(local_t * fps, 0.0, length - 1)


def resample_actions(actions: np.ndarray, pos: np.ndarray, gripper: np.ndarray, interpolation: Interp) -> np.ndarray:
    """actions (T, D) at fractional positions pos (K,) -> (K, D); gripper (D,) bool dims take the nearest."""
    eps = 1e-6  # ticks that land on a frame (up to float error) take that frame
    lo = np.floor(pos + eps).astype(np.int64)
    lo = np.minimum(lo, len(actions) - 1)
    if interpolation == "hold":
        out = actions[lo].astype(np.float64)
    elif interpolation == "linear":
        hi = np.minimum(lo + 1, len(actions) - 1)
        frac = np.clip(pos - lo, 0.0, 1.0)[:, None]
        out = (1 - frac) * actions[lo] + frac * actions[hi]
    else:
        raise ChorusError(f"unknown interpolation '{interpolation}' (use 'hold' or 'linear')")
    nearest = np.minimum(np.ceil(pos - 0.5 - eps).astype(np.int64), len(actions) - 1)  # ties: the earlier step
    out[:, gripper] = actions[nearest][:, gripper]
    return out.astype(np.float32)


class CentralizedTeamDataset(torch.utils.data.Dataset):
    """Team-wide samples: all robots' observations and the joint action chunk at one common rate.

    An item: ``images`` {"<robot>.<camera>": (h, w, 3) uint8}, ``image_masks``, ``state`` (32,) (robots'
    normalised states concatenated, zero-padded), ``actions`` (H, 32) (joint action, robots' normalised
    actions concatenated per step), ``action_dim_mask``, ``action_is_pad`` (H,), ``prompt`` and ``time``.
    ``layout`` says which slice of the joint vectors belongs to which robot.
    """

    def __init__(
        self,
        team: TeamDataset,
        stats: dict[str, RobotStats],
        config: CentralizedConfig = CentralizedConfig(),
        *,
        episodes: list[int] | None = None,
        frame_source: FrameSource = "video",
    ) -> None:
        """``frame_source``: decode frames per tick from video, or each episode once into memory."""
        self.team, self.config = team, config
        rates = [r.fps for r in team.robots]
        if config.rate not in ("downsample", "upsample"):
            raise ChorusError(f"unknown rate mode '{config.rate}' (use 'downsample' or 'upsample')")
        self.rate = float(min(rates) if config.rate == "downsample" else max(rates))
        self.layout: dict[str, tuple[int, int]] = {}
        a0 = s0 = 0
        self.state_layout: dict[str, tuple[int, int]] = {}
        for r in team.robots:
            self.layout[r.name] = (a0, a0 + r.spec.action_dim)
            self.state_layout[r.name] = (s0, s0 + r.spec.state_dim)
            a0 += r.spec.action_dim
            s0 += r.spec.state_dim
        if a0 > MAX_DIM or s0 > MAX_DIM:
            raise ChorusError(
                f"the joint team action/state has {a0}/{s0} dims, more than the {MAX_DIM} the model "
                "takes; a centralized policy cannot represent this team"
            )
        self.action_norm = {r.name: Normalizer.from_stats(stats[r.name].action, config.norm_mode) for r in team.robots}
        self.state_norm = {r.name: Normalizer.from_stats(stats[r.name].state, config.norm_mode) for r in team.robots}
        self.episodes = list(range(team.num_episodes)) if episodes is None else list(episodes)
        self.windows: dict[int, tuple[float, int]] = {}  # episode -> (first tick on the shared clock, tick count)
        rows = []
        for e in self.episodes:
            starts = [team.start_time(e, r.name) for r in team.robots]
            ends = [s + r.dataset.episode(e).timestamps[-1] for s, r in zip(starts, team.robots, strict=True)]
            t0, t1 = max(starts), min(ends)
            n = int(np.floor((t1 - t0) * self.rate + 1e-6)) + 1 if t1 >= t0 else 0
            self.windows[e] = (t0, n)
            rows.extend((e, k) for k in range(n))
        if not rows:
            raise ChorusError("no team episode has a time window that every robot covers")
        self._index = np.asarray(rows, dtype=np.int64)
        self.frames = EpisodeFrames(frame_source)

    def __len__(self) -> int:
        return len(self._index)

    def _positions(self, e: int, ticks: np.ndarray, robot_name: str) -> np.ndarray:
        r = self.team.robot(robot_name)
        ep = r.dataset.episode(e)
        local = ticks - self.team.start_time(e, robot_name)
        return resample_positions(local, r.fps, ep.length)

    def joint_actions(self, e: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Raw (unnormalised) joint actions (H, sum of action dims) from tick k, and the (H,) pad mask."""
        t0, n = self.windows[e]
        ks = np.arange(k, k + self.config.horizon)
        is_pad = ks >= n
        ticks = t0 + np.minimum(ks, n - 1) / self.rate
        parts = []
        for r in self.team.robots:
            ep = r.dataset.episode(e)
            pos = self._positions(e, ticks, r.name)
            parts.append(resample_actions(ep.action, pos, r.spec.gripper_action_mask, self.config.interpolation))
        return np.concatenate(parts, axis=1), is_pad

    def raw_tick(self, e: int, k: int) -> dict[str, Any]:
        """Tick k of episode e before normalisation: every robot's latest state and camera frames at or
        before the tick (``state`` {robot: (state_dim,)}, ``images`` {robot: {camera: (H, W, 3)}}) and the
        joint action chunk from the tick (``actions`` (H, sum of action dims), ``action_is_pad`` (H,)).
        Where every robot records ``observation.environment_state``, ``env_state`` {robot: (k,)} is its
        latest at or before the tick (else None)."""
        t0, _ = self.windows[e]
        tick = np.array([t0 + k / self.rate])
        actions, is_pad = self.joint_actions(e, k)
        states, images, env = {}, {}, {}
        for r in self.team.robots:
            ep = r.dataset.episode(e)
            f = int(np.floor(self._positions(e, tick, r.name)[0] + 1e-6))  # latest frame at or before the tick
            states[r.name] = ep.state[f]
            images[r.name] = self.frames.get(r, ep, f)
            if ep.env_state is not None:
                env[r.name] = ep.env_state[f]
        return {
            "time": float(tick[0]),
            "state": states,
            "images": images,
            "env_state": env if len(env) == len(self.team.robots) else None,
            "actions": actions,
            "action_is_pad": is_pad,
        }

    def __getitem__(self, i: int) -> dict[str, Any]:
        e, k = (int(v) for v in self._index[i])
        raw = self.raw_tick(e, k)
        actions, is_pad = raw["actions"], raw["action_is_pad"]
        norm_parts, states, images, masks = [], [], {}, {}
        for r in self.team.robots:
            a, b = self.layout[r.name]
            norm_parts.append(self.action_norm[r.name].normalize(actions[:, a:b]))
            states.append(self.state_norm[r.name].normalize(raw["state"][r.name]))
            for cam, img in raw["images"][r.name].items():
                images[f"{r.name}.{cam}"] = torch.from_numpy(resize_image(img, self.config.image_hw))
                masks[f"{r.name}.{cam}"] = torch.tensor(True)
        state, state_mask = pad_dims(np.concatenate(states))
        joint, action_mask = pad_dims(np.concatenate(norm_parts, axis=1))
        names = ", ".join(f"{r.spec.token} {r.entry.role}" for r in self.team.robots)
        return {
            "episode_index": e,
            "tick": k,
            "time": raw["time"],
            "prompt": f"Team: {names} {self.team.manifest.task}",
            "state": torch.from_numpy(state),
            "state_dim_mask": torch.from_numpy(state_mask),
            "actions": torch.from_numpy(joint),
            "action_dim_mask": torch.from_numpy(action_mask),
            "action_is_pad": torch.from_numpy(is_pad),
            "images": images,
            "image_masks": masks,
        }
