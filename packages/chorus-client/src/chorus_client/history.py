"""The robot's last few observations, for policies that condition on a short history (diffusion
policy's ``n_obs_steps``): push one observation per control tick, send ``stacked()`` with a query.

>>> import numpy as np
>>> h = ObservationHistory(2)
>>> h.push({"images": {"top": np.zeros((4, 4, 3), np.uint8)}, "state": np.zeros(3, np.float32)})
>>> h.stacked()["state"].shape, h.stacked()["images"]["top"].shape  # the first frame is repeated
((2, 3), (2, 4, 4, 3))
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np


class ObservationHistory:
    def __init__(self, n: int) -> None:
        if n < 1:
            raise ValueError(f"history length must be at least 1, got {n}")
        self.n = n
        self._frames: deque[dict[str, Any]] = deque(maxlen=n)

    def push(self, obs: dict[str, Any]) -> None:
        """Add this tick's observation ({"images": {camera: (H, W, 3)}, "state": (D,)}, plus any extra keys)."""
        self._frames.append(obs)

    def clear(self) -> None:
        self._frames.clear()

    def stacked(self) -> dict[str, Any]:
        """The last n observations stacked oldest first; before n ticks the oldest is repeated. Keys other
        than images and state come from the newest observation."""
        if not self._frames:
            raise ValueError("no observation pushed yet")
        frames = list(self._frames)
        frames = [frames[0]] * (self.n - len(frames)) + frames
        newest = frames[-1]
        out = {k: v for k, v in newest.items() if k not in ("images", "state")}
        out["images"] = {cam: np.stack([f["images"][cam] for f in frames]) for cam in newest["images"]}
        out["state"] = np.stack([np.asarray(f["state"]) for f in frames])
        return out
