"""Normalisation statistics as values: a vector quantity's stats (:class:`ArrayStats`) and a robot's
state and action stats (:class:`RobotStats`). Computed and stored by ``chorus.data.stats``, read by the
transform pipeline (``chorus.transforms``) and carried in every checkpoint."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from chorus.errors import ChorusError


@dataclass(frozen=True)
class ArrayStats:
    """Statistics of one vector quantity over all of a robot's frames, each (D,) float64."""

    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    count: int

    @classmethod
    def compute(cls, x: np.ndarray) -> ArrayStats:
        """Exact statistics of x (N, D)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or len(x) == 0:
            raise ChorusError(f"stats need a non-empty (N, D) array, got shape {x.shape}")
        q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
        return cls(x.mean(0), x.std(0), x.min(0), x.max(0), q01, q99, len(x))

    @property
    def dim(self) -> int:
        return len(self.mean)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {k: getattr(self, k).tolist() for k in ("mean", "std", "min", "max", "q01", "q99")}
        out["count"] = self.count
        return out

    @classmethod
    def from_json(cls, obj: dict[str, Any], where: str = "") -> ArrayStats:
        try:
            arrays = {k: np.asarray(obj[k], dtype=np.float64) for k in ("mean", "std", "min", "max", "q01", "q99")}
            count = int(obj["count"])
        except (KeyError, TypeError, ValueError) as e:
            raise ChorusError(f"{where}: malformed stats ({e})") from None
        dims = {a.shape for a in arrays.values()}
        if len(dims) != 1 or len(next(iter(dims))) != 1:
            raise ChorusError(f"{where}: stats arrays must all be vectors of one length, got {dims}")
        return cls(count=count, **arrays)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ArrayStats):
            return NotImplemented
        return self.count == other.count and all(
            np.array_equal(getattr(self, k), getattr(other, k)) for k in ("mean", "std", "min", "max", "q01", "q99")
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class RobotStats:
    """A robot's state and action statistics, in its own (unpadded) layout."""

    state: ArrayStats
    action: ArrayStats
