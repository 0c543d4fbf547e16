"""State sensitivity, behind `chorus eval sensitivity`: which of its own state dims does a policy's plan
hang on, bin by bin?

π0.5 writes the normalised state into its prompt in 256 bins (``chorus.models.tokenizer``). On a robot's
own demonstrated ticks (``ticks`` per episode, evenly spread, cut exactly as training cut them) each real
state dim in turn is moved up and down by each of ``bins`` state bins and the chunk is planned again from
the same noise; the same with every camera blanked is the yardstick. Per dim and shift, per action group:
how far the plan moves (the largest distance over the chunk, in the group's own units: m, rad, gripper
fraction), averaged over ticks and both signs, and on what share of them it moves further than blanking
every camera does at that tick. A dependence that lives in one phase (a wait) shows in the share where
the average over the whole episode dilutes it.

A dim one bin of which moves the plan further than every camera does is one the policy keys on. A scripted
demonstrator holds a base or a pose still to the millimetre while it waits, so "this dim exactly as it
was" can stand for the wait, and the policy's own loop then moves it by a bin (three_robot_transport's
YAM-2 drove off on a 1 cm creep of its own odometry: docs/experiments.md, Q4). ``--data.state-noise``
trains that dependence away (docs/training.md).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chorus.errors import ChorusError
from chorus.eval.teacher import ITEM_KEYS
from chorus.models.tokenizer import STATE_BINS

BIN = 2.0 / STATE_BINS  # one prompt state bin, in normalised units


@dataclass
class DimRow:
    name: str
    bin_size: float  # one state bin in the dim's own units
    moves: dict[int, dict[str, float]]  # bins -> action group -> mean largest move of the plan
    beyond: dict[int, dict[str, float]]  # bins -> action group -> share of ticks it moves further than the cameras

    def worst(self, bins: int) -> tuple[str, float]:
        """The action group this shift moves further than the cameras on the most ticks, and that share."""
        group = max(self.beyond[bins], key=lambda g: (self.beyond[bins][g], self.moves[bins][g]))
        return group, self.beyond[bins][group]


@dataclass
class SensitivityReport:
    robot: str
    data: str
    episodes: int
    ticks: int
    groups: list[str]
    cameras: dict[str, float]  # action group -> mean largest move with every camera blanked
    rows: list[DimRow]  # most sensitive first (the share at the smallest shift)

    def lines(self) -> list[str]:
        bins = sorted(self.rows[0].moves) if self.rows else []
        cams = ", ".join(f"{g} {self.cameras[g]:.4f}" for g in self.groups)
        out = [
            f"{self.robot}: {self.ticks} ticks of {self.episodes} demonstrations; blanking every camera moves "
            f"the plan by {cams} (largest over the chunk, mean over ticks)",
            f"each state dim moved by {', '.join(f'±{b}' for b in bins)} of the prompt's {STATE_BINS} bins; "
            "per shift the group it moves further than blanking the cameras on the most ticks: share, mean move",
        ]
        for r in self.rows:
            cells = []
            for b in bins:
                g, share = r.worst(b)
                cells.append(f"±{b}: {g} on {share:.0%} of ticks, mean {r.moves[b][g]:.4f}")
            out.append(f"  {r.name:12s} (1 bin = {r.bin_size:.2g})  " + "; ".join(cells))
        return out

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def state_sensitivity(
    policy: Any,
    data: str | Path,
    robot: str,
    *,
    bins: Sequence[int] = (1, 6),
    ticks: int = 4,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> SensitivityReport:
    """``policy``: a :class:`chorus.policy.Policy` serving ``robot``; ``data``: a team dataset with that
    robot's demonstrations. ``progress(done, total)`` after each episode."""
    from chorus.data.team import TeamDataset
    from chorus.data.tuples import TeamTupleDataset, TupleConfig

    if robot not in policy.robots:
        raise ChorusError(
            f"this policy serves {sorted(policy.robots)}, not '{robot}': name one of those, or give the checkpoint "
            f"that serves '{robot}'"
        )
    bins = sorted(set(bins))
    if not bins or bins[0] < 1 or bins[-1] > STATE_BINS:
        raise ChorusError(f"--bins takes shifts of 1..{STATE_BINS} state bins, got {list(bins)}")
    if ticks < 1:
        raise ChorusError(f"--ticks is how many ticks of each demonstration to probe (≥ 1), got {ticks}")
    team = TeamDataset(data)
    if robot not in team.robot_names:
        raise ChorusError(f"{data} has no robot '{robot}' (robots: {team.robot_names})")
    meta, spec = policy.meta, policy.robots[robot].spec
    config = TupleConfig(horizon=policy.horizon, image_hw=meta.image_hw, norm_mode=meta.norm_mode,
                         min_spread=meta.min_spread, delta_groups=meta.delta_groups, blind=meta.blind)  # fmt: skip
    tuples = TeamTupleDataset(team, policy.stats, config)
    pipe = policy.pipelines[robot]
    groups = list(dict.fromkeys(d.group for d in spec.action))
    idx = {g: [i for i, d in enumerate(spec.action) if d.group == g] for g in groups}
    dims = spec.state_dim
    shifts = [(d, s * b) for d in range(dims) for b in bins for s in (1, -1)]  # (state dim, signed bins)
    episodes = team.episodes_of(robot)
    cam_moves: list[np.ndarray] = []  # per tick: (groups,)
    dim_moves: list[np.ndarray] = []  # per tick: (shifts, groups)
    g = torch.Generator().manual_seed(seed)
    for n, e in enumerate(episodes):
        ep = team.robot(robot).dataset.episode(e)
        for t in np.unique(np.linspace(0, ep.length - 1, ticks).round().astype(int)):
            it = tuples[tuples.tuple_index(robot, e, int(t))]
            item = {k: it[k] for k in ITEM_KEYS}
            raw_state = ep.state[t].astype(np.float64)  # the state the tuple was cut from
            batch = [item, {**item, "images": {c: torch.zeros_like(v) for c, v in item["images"].items()}}]
            for d, k in shifts:
                state = item["state"].clone()
                state[d] += k * BIN
                batch.append({**item, "state": state})
            noise = torch.randn(1, policy.horizon, policy.model.config.action_dim, generator=g) * policy.noise_scale
            chunks = policy.sample(batch, noise=noise.expand(len(batch), -1, -1).contiguous())  # (B, H, 32)
            plans = np.stack([pipe.outputs(c, raw_state) for c in chunks])  # (B, H, action_dim)
            moved = np.stack([np.linalg.norm(plans[:, :, idx[gr]] - plans[:1, :, idx[gr]], axis=-1).max(-1)
                              for gr in groups], axis=-1)  # (B, groups)  # fmt: skip
            cam_moves.append(moved[1])
            dim_moves.append(moved[2:])
        if progress is not None:
            progress(n + 1, len(episodes))
    if not dim_moves:
        raise ChorusError(f"{data} holds no ticks of '{robot}' to probe")
    cam = np.stack(cam_moves)  # (ticks, groups)
    per = np.stack(dim_moves)  # (ticks, shifts, groups)
    # further than the cameras at that tick, and more than numerical noise (5 % of their mean move)
    bar = np.maximum(cam, 0.05 * cam.mean(0))[:, None, :]  # (ticks, 1, groups)
    beyond = (per > bar).mean(0)  # (shifts, groups)
    mean = per.mean(0)  # (shifts, groups)
    bin_size = pipe.state_norm.scale * BIN  # (dims,) one bin in data units
    rows = []
    for d in range(dims):
        moves, shares = {}, {}
        for b in bins:
            both = [i for i, (dd, k) in enumerate(shifts) if dd == d and abs(k) == b]
            moves[b] = {gr: float(mean[both, j].mean()) for j, gr in enumerate(groups)}
            shares[b] = {gr: float(beyond[both, j].mean()) for j, gr in enumerate(groups)}
        rows.append(DimRow(spec.state[d].name, float(bin_size[d]), moves, shares))
    cameras = {gr: float(cam[:, j].mean()) for j, gr in enumerate(groups)}
    rows.sort(key=lambda r: (-r.worst(bins[0])[1], -max(r.moves[bins[0]].values())))
    return SensitivityReport(robot, str(data), len(episodes), len(dim_moves), groups, cameras, rows)


def write_json(report: SensitivityReport, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report.to_json(), indent=1) + "\n")
