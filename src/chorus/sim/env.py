"""A PettingZoo ``ParallelEnv``-style wrapper for lockstep use (trainers, tests), with Gymnasium spaces.

One ``step`` advances the team by one tick of its fastest robot. A robot acts only on its own ticks
(``infos[agent]["acting"]``); between them its last command is held and an action given for it is
ignored, exactly as on the real robots. Rewards are 0 until the last step, which pays the task's
score (1, 0.5 or 0) to every agent.

>>> env = TeamParallelEnv("handover")
>>> obs, infos = env.reset(seed=0)
>>> env.agents, obs["yam"]["state"].shape, env.action_space("kinova").shape
(['yam', 'kinova'], (10,), (11,))
>>> env.close()
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from chorus.errors import ChorusError
from chorus.sim.tasks import Task, TaskConfig, get_task
from chorus.sim.team import SimTeam


def _finite(x: float, fallback: float) -> float:
    return float(x) if np.isfinite(x) else fallback


class TeamParallelEnv:
    metadata: ClassVar[dict] = {"name": "chorus_team_v0", "render_modes": ["rgb_array"]}

    def __init__(self, task: str | Task, *, image_hw: tuple[int, int] = (64, 64), distractors: bool = False) -> None:
        self.task = task if isinstance(task, Task) else get_task(task, TaskConfig(image_hw, distractors))
        placements = self.task.robots()
        self.possible_agents = [p.name for p in placements]
        self.agents: list[str] = []
        self._specs = {p.name: p.spec for p in placements}
        rates = {n: s.control_hz for n, s in self._specs.items()}
        self.tick_hz = max(rates.values())
        self._every = {}
        for n, hz in rates.items():
            k = self.tick_hz / hz
            if abs(k - round(k)) > 1e-9:
                raise ChorusError(
                    f"robot '{n}' runs at {hz:g} Hz, which does not divide the team's {self.tick_hz:g} Hz"
                )
            self._every[n] = round(k)
        self.team: SimTeam | None = None
        self._tick = 0

    # ------------------------------------------------------------------------------------------- spaces
    def observation_space(self, agent: str) -> spaces.Dict:
        s = self._specs[agent]
        return spaces.Dict(
            {
                "state": spaces.Box(-np.inf, np.inf, (s.state_dim,), np.float32),
                "images": spaces.Dict(
                    {c.name: spaces.Box(0, 255, (c.height, c.width, 3), np.uint8) for c in s.cameras}
                ),
            }
        )

    def action_space(self, agent: str) -> spaces.Box:
        s = self._specs[agent]
        low = np.array([_finite(d.low, -1e3) for d in s.action], np.float32)
        high = np.array([_finite(d.high, 1e3) for d in s.action], np.float32)
        return spaces.Box(low, high, dtype=np.float32)

    # ------------------------------------------------------------------------------------------- episode
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        if self.team is not None:
            self.team.close()
        self.team = SimTeam(self.task, seed=0 if seed is None else seed)
        self.agents = list(self.possible_agents)
        self._tick = 0
        return self._observe(), {a: {"acting": True, "time": 0.0} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        if self.team is None or not self.agents:
            raise ChorusError("call reset() before step()")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ChorusError(f"actions for unknown agents {sorted(unknown)}; agents are {self.agents}")
        acting = {a: self._tick % self._every[a] == 0 for a in self.agents}
        for a, act in actions.items():
            if acting[a]:
                self.team.handles[a].act(act)
        self._tick += 1
        t = self._tick / self.tick_hz
        self.team.advance_to(t)
        done = t >= self.task.horizon_s - 1e-9
        score = self.team.score()
        obs = self._observe()
        rewards = dict.fromkeys(self.agents, score if done else 0.0)
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, done)
        infos: dict[str, Any] = {
            a: {"acting": self._tick % self._every[a] == 0, "time": t, "score": score} for a in self.agents
        }
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def _observe(self) -> dict[str, dict]:
        assert self.team is not None
        out = {}
        for a in self.possible_agents:
            o = self.team.handles[a].observe()
            out[a] = {"state": o["state"], "images": o["images"]}
        return out

    def render(self) -> np.ndarray:
        if self.team is None:
            raise ChorusError("call reset() before render()")
        return self.team.world.render("overview", 240, 320)

    def close(self) -> None:
        if self.team is not None:
            self.team.close()
            self.team = None
