"""How a team is deployed against its policy server(s): who queries, with what observation, and which
robots execute which part of each answer.

A :class:`Deployment` turns the robots a policy drives into controllers. CHORUS and every decentralized
method use :data:`DECENTRALIZED`: one controller per robot, its own client, its own observation, its own
actions. The centralized baseline brings its own (``chorus.baselines.centralized.deploy``): one
controller for the whole team, whose query gathers every robot's observation and whose answer is split.
The rollout loop runs any deployment the same way and knows none by name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from chorus.errors import ChorusError


@dataclass(frozen=True)
class ControllerPlan:
    """One controller: the client it queries, how it observes, and what each robot executes."""

    client: str  # the name it connects as (a robot of the policy, or a team)
    observe: Callable[[], dict[str, Any]]  # the observation a query carries
    slices: dict[str, np.ndarray]  # robot -> indices of the answer's command that robot executes
    initial: np.ndarray  # the command before the first answer arrives
    hz: float  # the controller's rate (its executor's ticks)


class Deployment(Protocol):
    name: str

    def clients(self, robots: list[str]) -> list[str]:
        """The clients to connect, given the robots the policy drives (scripted teammates excluded)."""
        ...

    def plan(self, client: str, spec: dict[str, Any], team: Any, robots: list[str]) -> ControllerPlan:
        """The controller of ``client``, from the server's metadata entry ``spec`` for it."""
        ...


def blank_cameras(obs: dict[str, Any]) -> dict[str, Any]:
    """``obs`` with every camera image zeroed, the state and everything else as they are (the probes'
    and ``EvalSettings.blind``'s blanking)."""
    return {**obs, "images": {k: np.zeros_like(v) for k, v in obs["images"].items()}}


def robot_observation(handle: Any) -> dict[str, Any]:
    """What one robot sends: its own cameras and state, nothing of its teammates."""
    o = handle.observe()
    return {"images": o["images"], "state": np.asarray(o["state"], np.float32)}


@dataclass(frozen=True)
class Decentralized:
    """Every robot its own client, observation and actions (CHORUS, and the per-robot baselines)."""

    name: str = "decentralized"

    def clients(self, robots: list[str]) -> list[str]:
        return list(robots)

    def plan(self, client: str, spec: dict[str, Any], team: Any, robots: list[str]) -> ControllerPlan:
        handle = team.handles[client]
        hz = float(spec["control_hz"])
        if abs(hz - handle.control_hz) > 1e-6:
            raise ChorusError(
                f"robot '{client}' runs at {handle.control_hz:g} Hz here, the policy was trained at {hz:g} Hz"
            )
        return ControllerPlan(
            client,
            lambda: robot_observation(handle),
            {client: np.arange(int(spec["action_dim"]))},
            team.world.current_action(client),
            hz,
        )


DECENTRALIZED = Decentralized()
