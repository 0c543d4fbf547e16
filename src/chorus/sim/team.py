"""A simulated team over one shared clock, and a real-robot-like handle per robot.

``SimTeam`` owns the world; ``RobotHandle.observe()`` returns only that robot's cameras and state,
``act(action)`` is non-blocking (the command is held until the robot's next one). Time advances only
through ``SimTeam.advance_to``, so a runtime can drive each robot at its own rate from its own thread
(every call takes the world's lock) while the simulation stays in simulated time.

>>> from chorus.sim.tasks import get_task
>>> team = SimTeam(get_task("basket_lift"), seed=0)
>>> obs = team.handles["arx"].observe()
>>> sorted(obs), obs["state"].shape, obs["images"]["top"].shape
(['images', 'state', 'time'], (10,), (64, 64, 3))
>>> team.close()
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction

import mujoco
import numpy as np

from chorus.embodiments import EmbodimentSpec
from chorus.errors import ChorusError
from chorus.sim.demonstrators import Demonstrators
from chorus.sim.tasks.base import Task
from chorus.sim.teleop import MissedGrasp, Operator, ReachNoise, WristWander
from chorus.sim.world import RobotPlacement, SimWorld, scene_xml

TRACK_DT = 0.02  # s between the task's outcome checks


class RobotHandle:
    """One robot as a deployment runtime sees it: its own observation, its own commands, the team clock."""

    def __init__(self, team: SimTeam, placement: RobotPlacement) -> None:
        self.team, self.name, self.spec = team, placement.name, placement.spec

    @property
    def control_hz(self) -> float:
        return self.spec.control_hz

    def now(self) -> float:
        return self.team.time

    def observe(self) -> dict[str, object]:
        """{"state": (state_dim,) float32, "images": {camera: (H, W, 3) uint8}, "time": s} — this robot only."""
        w = self.team.world
        with w.lock:
            images = {c.name: w.render(f"{self.name}/{c.name}", c.height, c.width) for c in self.spec.cameras}
            return {"state": w.state(self.name).astype(np.float32), "images": images, "time": w.time}

    def act(self, action: np.ndarray) -> None:
        """Set this robot's command (clipped to its limits); returns at once. Bad input raises ChorusError and
        leaves the previous command (and every other robot) untouched."""
        self.team.world.set_action(self.name, action)


class SimTeam:
    """A task's scene and team, built for one episode (``seed`` sets object placement and operators)."""

    def __init__(self, task: Task, *, seed: int = 0) -> None:
        self.task = task
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        task.configure_episode(self.rng)
        self.placements = task.robots()
        xml = scene_xml(task.scene(self.rng), self.placements, overview=task.overview)
        self.world = SimWorld(xml, self.placements)
        self.world.settle()
        task.reset_outcome()
        self.handles = {p.name: RobotHandle(self, p) for p in self.placements}
        self._tracked_until = 0.0

    @property
    def model(self) -> mujoco.MjModel:
        return self.world.model

    @property
    def time(self) -> float:
        return self.world.time

    @property
    def specs(self) -> dict[str, EmbodimentSpec]:
        return {p.name: p.spec for p in self.placements}

    def advance_to(self, t: float) -> None:
        """Simulate until ``t`` (s), checking the task's outcome every TRACK_DT."""
        while self._tracked_until + TRACK_DT <= t + 1e-9:
            self._tracked_until += TRACK_DT
            self.world.advance_to(self._tracked_until)
            self.task.track(self.world)
        self.world.advance_to(t)

    def score(self) -> float:
        return self.task.score()

    def close(self) -> None:
        self.world.close()

    # ------------------------------------------------------------------------------------------- views
    def collisions(self, *, static: tuple[str, ...] = (), margin: float = 0.0) -> list[tuple[str, str]]:
        """Robots overlapping each other or a named static geom now (see ``SimWorld.collisions``)."""
        return self.world.collisions(static=static, margin=margin)

    def visible(self, robot: str) -> dict[str, bool]:
        """Whether each teammate ``robot`` watches (``Task.watches``), and the task's workspace, shows in at least
        one of its cameras."""
        seen: set[int] = set()
        for c in self.handles[robot].spec.cameras:
            seg = self.world.render(f"{robot}/{c.name}", c.height, c.width, segmentation=True)
            ids, kinds = seg[..., 0], seg[..., 1]
            seen |= set(np.unique(ids[kinds == int(mujoco.mjtObj.mjOBJ_GEOM)]).tolist())
        out = {m: bool(seen & self.world.robot_geoms(m)) for m in self.task.watches(robot, list(self.handles))}
        out["workspace"] = bool(seen & self.task.workspace_geoms(self.world))
        return out


def tick_schedule(rates: dict[str, float], horizon_s: float) -> list[tuple[float, list[str]]]:
    """Control ticks of every robot on the shared clock, merged: [(t, [robots ticking at t])]."""
    events: dict[Fraction, list[str]] = {}
    for name, hz in rates.items():
        step = Fraction(1) / Fraction(hz).limit_denominator(1000)
        n = math.floor(horizon_s / float(step) + 1e-9)
        for k in range(n):
            events.setdefault(k * step, []).append(name)
    return [(float(t), names) for t, names in sorted(events.items())]


@dataclass
class Recording:
    """One robot's stream at its own rate: what it saw, measured, and commanded."""

    times: list[float] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    images: list[dict[str, np.ndarray]] = field(default_factory=list)
    #: per step, the task's look target (Task.look_target): privileged, for training's image read-out only
    env_states: list[np.ndarray] = field(default_factory=list)

    def cut(self, n: int) -> Recording:
        """The first ``n`` steps."""
        return Recording(self.times[:n], self.states[:n], self.actions[:n], self.images[:n], self.env_states[:n])

    def write_to(self, buffer) -> None:  # buffer: chorus.data.lerobot_v3.EpisodeBuffer
        """Append every recorded control step to a dataset episode."""
        envs = self.env_states or [None] * len(self.states)
        for state, action, images, env in zip(self.states, self.actions, self.images, envs, strict=True):
            buffer.add_frame(state=state, action=action, images=images, env_state=env)


@dataclass
class EpisodeResult:
    seed: int
    score: float
    outcome: dict[str, bool]
    recordings: dict[str, Recording]
    visibility: dict[str, float]  # per robot: fraction of checked ticks where teammates and workspace showed
    sim_seconds: float


Controller = Callable[[float, dict[str, object]], np.ndarray]


def run_episode(
    team: SimTeam,
    controllers: dict[str, Controller],
    *,
    record: bool = False,
    check_visibility_every: int = 0,
    horizon_s: float | None = None,
    on_tick: Callable[[float, SimTeam], None] | None = None,
    stop_after_success_s: float | None = None,
) -> EpisodeResult:
    """Lockstep rollout: at each robot's own ticks, observe -> controller(t, obs) -> act.

    ``check_visibility_every`` = k > 0 checks the collection rule (teammates and workspace in view) on
    every k-th tick of each robot. ``stop_after_success_s``: end the episode this long after the task
    first scores 1 (as an operator stops recording once the job is done) instead of at the horizon.
    """
    horizon = horizon_s or team.task.horizon_s
    succeeded_at: float | None = None
    rates = {n: h.control_hz for n, h in team.handles.items()}
    recs = {n: Recording() for n in team.handles}
    vis_ok = dict.fromkeys(team.handles, 0)
    vis_n = dict.fromkeys(team.handles, 0)
    counts = dict.fromkeys(team.handles, 0)
    for t, names in tick_schedule(rates, horizon):
        team.advance_to(t)
        for name in names:
            h = team.handles[name]
            obs = h.observe() if record or not getattr(controllers[name], "privileged", False) else {"time": t}
            ctl = controllers[name]
            action = np.asarray(ctl(t, obs), np.float64)
            h.act(action)
            if record:
                # a controller that sent the hand off its own command (reach noise) records its own command
                label = ctl.label() if hasattr(ctl, "label") else None
                recorded = team.world.current_action(name) if label is None else team.world.as_recorded(name, label)
                r = recs[name]
                r.times.append(t)
                r.states.append(obs["state"])
                r.actions.append(recorded.astype(np.float32))
                r.images.append(obs["images"])
                look = team.task.look_target(team.world, name)
                if look is not None:
                    r.env_states.append(np.asarray(look, np.float32))
            if check_visibility_every and counts[name] % check_visibility_every == 0:
                v = team.visible(name)
                vis_n[name] += 1
                vis_ok[name] += int(all(v.values()))
            counts[name] += 1
        if on_tick is not None:
            on_tick(t, team)
        if stop_after_success_s is not None:
            if succeeded_at is None and team.score() >= 1.0:
                succeeded_at = t
            if succeeded_at is not None and t >= succeeded_at + stop_after_success_s:
                horizon = t
                break
    team.advance_to(horizon)
    visibility = {n: (vis_ok[n] / vis_n[n] if vis_n[n] else float("nan")) for n in team.handles}
    return EpisodeResult(team.seed, team.score(), dict(team.task.outcome), recs, visibility, horizon)


def scripted_controllers(team: SimTeam, demonstrators: Demonstrators | None = None) -> dict[str, Controller]:
    """The task's scripted operators as controllers (they read privileged state, not the observation), varied
    as ``demonstrators`` says (:class:`chorus.sim.demonstrators.Demonstrators`; default none of it):

    - ``reach_noise`` > 0 (m, std per axis): while reaching, each operator's hand is sent off its own path by
      a slowly varying offset and the operator's own command is what gets recorded (DART-style noise
      injection, :class:`chorus.sim.teleop.ReachNoise`); a script names its reach phases in ``NOISY_PHASES``.
    - ``wrist_wander`` > 0 (rad): each operator's commanded orientation wanders by up to that much per axis
      (:class:`chorus.sim.teleop.WristWander`).
    - ``retry_share`` > 0: in that share of episodes each robot of the task's ``retries`` closes
      its first grasp on air, feels it and grasps again (:class:`chorus.sim.teleop.MissedGrasp`).

    Each draws from a generator of its own, seeded from the episode's seed and the robot's name, so the scene
    and every other draw of the episode stay those of the same seed without it."""
    d = (demonstrators or Demonstrators()).check_for(team.task)
    ops = team.task.operators(team.world, team.rng)

    def wrap(name: str, script: object) -> Controller:
        op = getattr(script, "op", None)
        if (d.reach_noise > 0 or d.wrist_wander > 0) and not isinstance(op, Operator):
            raise ChorusError(
                f"task '{team.task.name}': the script of '{name}' has no operator to add reach noise or wrist "
                "wander to; collect it without them"
            )
        own = [team.seed, zlib.crc32(name.encode())]  # this robot's own draws, apart from the scene's
        if d.reach_noise > 0:
            op.noise = ReachNoise(d.reach_noise, np.random.default_rng(own))
            op.noisy_phases = tuple(getattr(script, "NOISY_PHASES", op.noisy_phases))
        if d.wrist_wander > 0:
            op.wander = WristWander(d.wrist_wander, np.random.default_rng([*own, 1]))
        if d.retry_share > 0 and name in team.task.retries:
            if not getattr(script, "MISSES", ()):
                raise ChorusError(f"task '{team.task.name}' names '{name}' among its retries, but its script has "
                                  "no misses to aim its first grasp at (``MISSES``)")  # fmt: skip
            op.retry = MissedGrasp(d.retry_share, np.random.default_rng([*own, 2]))

        def act(t: float, _obs: dict[str, object]) -> np.ndarray:
            return script.action(t)  # type: ignore[attr-defined]

        act.privileged = True  # type: ignore[attr-defined]
        if isinstance(op, Operator):
            act.label = lambda: op.label  # type: ignore[attr-defined]
        return act

    missing = set(team.handles) - set(ops)
    if missing:
        raise ChorusError(f"task '{team.task.name}' has no scripted operator for {sorted(missing)}")
    return {n: wrap(n, ops[n]) for n in team.handles}
