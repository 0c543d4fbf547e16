"""What the policy server serves: anything that says what it serves, checks a query, and answers a batch.

:class:`chorus.policy.Policy` (CHORUS and the VLA baselines) and the diffusion baseline's
``DiffusionRobots`` implement it; :class:`chorus.serving.server.PolicyServer` takes any of them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from chorus.policy import Query


@runtime_checkable
class ServedPolicy(Protocol):
    #: the robots it serves (their names are what a query's ``robot`` may say)
    robots: Mapping[str, Any]

    def metadata(self) -> dict[str, Any]:
        """What a client learns on connecting: per robot its rate, action layout and limits, cameras,
        horizon, how many observations a query carries; the sampling noise scale; accepted instructions."""
        ...

    def check(self, robot: str, obs: Mapping[str, Any]) -> None:
        """Raise ``ObservationError`` unless ``obs`` is exactly what ``robot`` sends."""
        ...

    def infer_batch(self, queries: Sequence[Query], *, checked: bool = False) -> list[np.ndarray]:
        """One answer per query, (horizon, action_dim) float32 in that robot's own layout and units."""
        ...
