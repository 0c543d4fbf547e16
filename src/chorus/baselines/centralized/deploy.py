"""How the centralized baseline is deployed: one controller for the whole team, at the policy's shared
rate, whose query gathers every robot's cameras (``<robot>_<camera>``) and concatenated states, and
whose answer, the joint action, is split: each robot executes its dims (``<robot>.<dim>``) at its own
ticks, holding the latest joint command between the policy's. The inter-robot communication the
paper's centralized formulation needs at inference, made explicit."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from chorus.baselines.centralized.data import TEAM_ROBOT, camera_name
from chorus.errors import ChorusError
from chorus.runtime.deployment import ControllerPlan


def gather(handles: dict[str, Any]) -> dict[str, Any]:
    """The centralized observation: every robot's cameras and concatenated states."""
    images, states = {}, []
    for name, h in handles.items():
        o = h.observe()
        images |= {camera_name(name, cam): img for cam, img in o["images"].items()}
        states.append(np.asarray(o["state"], np.float32))
    return {"images": images, "state": np.concatenate(states)}


def team_slices(spec: dict[str, Any], robots: list[str]) -> dict[str, np.ndarray]:
    """Which part of the joint action each robot executes (dims named ``<robot>.<dim>``)."""
    out = {n: np.array([i for i, a in enumerate(spec["action_names"]) if a.startswith(f"{n}.")]) for n in robots}
    missing = [n for n, idx in out.items() if len(idx) == 0]
    if missing:
        raise ChorusError(f"the centralized policy has no actions for robot(s) {missing} of this task")
    return out


@dataclass(frozen=True)
class Centralized:
    """One client (``team``) for every robot."""

    name: str = "centralized"

    def clients(self, robots: list[str]) -> list[str]:
        return [TEAM_ROBOT]

    def plan(self, client: str, spec: dict[str, Any], team: Any, robots: list[str]) -> ControllerPlan:
        everyone = list(team.handles)
        if sorted(robots) != sorted(everyone):
            raise ChorusError("a centralized policy drives the whole team; scripted teammates need decentralized runs")
        return ControllerPlan(
            client,
            lambda: gather(team.handles),
            team_slices(spec, everyone),
            np.concatenate([team.world.current_action(n) for n in everyone]),
            float(spec["control_hz"]),
        )


CENTRALIZED = Centralized()
