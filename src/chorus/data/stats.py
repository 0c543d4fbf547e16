"""Per-robot normalisation statistics: computed by `chorus data stats`, stored as JSON with the data.

Stats are data, not code: they are written next to the team (``norm_stats.json``) and, later, into every
checkpoint. Values are float64 and JSON keeps every digit, so a save/load round trip is exact.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from chorus.data.lerobot_v3 import atomic_write_json, read_json
from chorus.errors import ChorusError, DataError
from chorus.normstats import ArrayStats, RobotStats

__all__ = ["ArrayStats", "RobotStats"]  # re-exported: the types live in chorus.normstats

NORM_STATS_NAME = "norm_stats.json"
NORM_STATS_FORMAT = "chorus.norm_stats/v1"


def compute_team_stats(team: Any, progress: Callable[[str, int], None] | None = None) -> dict[str, RobotStats]:
    """Stats of every robot of a team (or single-robot corpus) over its committed episodes."""
    out = {}
    for r in team.robots:
        eps = [r.dataset.episode(i) for i in team.episodes_of(r.name)]
        out[r.name] = RobotStats(
            ArrayStats.compute(np.concatenate([e.state for e in eps])),
            ArrayStats.compute(np.concatenate([e.action for e in eps])),
        )
        if progress is not None:
            progress(r.name, sum(e.length for e in eps))
    return out


def delta_action_stats(
    team: Any, stats: dict[str, RobotStats], groups: tuple[str, ...], horizon: int, *, max_samples: int = 400_000
) -> dict[str, RobotStats]:
    """``stats`` with each robot's action stats replaced by those of what the model is trained on when the
    dims of ``groups`` are deltas: ``a[t+k] - s[t]`` for k < ``horizon`` (edge-repeated at the episode end)
    over every committed frame t. Absolute dims keep their values; the state stats are unchanged. At most
    ``max_samples`` chunk rows per robot are used (frames strided evenly), so big datasets stay cheap."""
    from chorus.transforms import DeltaActions

    if not groups:
        return dict(stats)
    out = dict(stats)
    for r in team.robots:
        delta = DeltaActions(r.spec, tuple(groups))
        if not delta:
            continue
        eps = [r.dataset.episode(i) for i in team.episodes_of(r.name)]
        frames = sum(e.length for e in eps)
        stride = max(1, -(-frames * horizon // max_samples))
        rows = []
        for e in eps:
            t = np.arange(0, e.length, stride)
            idx = np.minimum(t[:, None] + np.arange(horizon)[None], e.length - 1)  # (n, H)
            a = delta.to_delta(e.action[idx], e.state[t][:, None, :])  # (n, H, action_dim)
            rows.append(a.reshape(-1, a.shape[-1]))
        out[r.name] = RobotStats(stats[r.name].state, ArrayStats.compute(np.concatenate(rows)))
    return out


def save_stats(path: str | Path, stats: dict[str, RobotStats]) -> None:
    atomic_write_json(
        Path(path),
        {
            "format": NORM_STATS_FORMAT,
            "robots": {name: {"state": s.state.to_json(), "action": s.action.to_json()} for name, s in stats.items()},
        },
    )


def load_stats(path: str | Path) -> dict[str, RobotStats]:
    path = Path(path)
    if not path.is_file():
        raise DataError(path, None, "norm stats are missing; compute them with `chorus data stats <team dir>`")
    obj = read_json(path, "norm stats")
    if not isinstance(obj, dict) or obj.get("format") != NORM_STATS_FORMAT:
        raise DataError(path, "format", f"expected '{NORM_STATS_FORMAT}'")
    out = {}
    for name, s in obj.get("robots", {}).items():
        try:
            out[name] = RobotStats(
                ArrayStats.from_json(s["state"], f"{path}: robots.{name}.state"),
                ArrayStats.from_json(s["action"], f"{path}: robots.{name}.action"),
            )
        except KeyError as e:
            raise DataError(path, f"robots.{name}.{e.args[0]}", "missing") from None
    return out


def check_finite(stats: ArrayStats, where: str) -> None:
    for k in ("mean", "std", "q01", "q99"):
        if not all(math.isfinite(v) for v in getattr(stats, k)):
            raise ChorusError(f"{where}: {k} has NaN or inf")
