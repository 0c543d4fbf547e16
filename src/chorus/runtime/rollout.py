"""Decentralized rollouts in simulation: every robot is its own client, executor and clock.

Each robot reads only its own observation from the simulated team, queries the policy server through
its own ``PolicyClient`` (the robot-side package), and runs its chunks at its own rate with its own
``ChunkExecutor``. Nothing passes between robots.

Simulated time (the default): the simulation waits while the server computes, and a reply becomes
usable ``inference_ms + network latency (+ jitter)`` of *simulated* time after its query, so a result
does not depend on how fast this machine is. Queries issued at the same simulated instant travel
concurrently, so the server batches them. ``realtime=True`` runs against the wall clock instead: the
simulation keeps pace with real time and every latency is what it really is.

The centralized baseline runs through the same loop with one controller for the whole team: at the
policy's shared rate it gathers every robot's observation into one query, and each robot executes its
slice of the latest joint command at its own ticks (held between the policy's ticks).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from chorus_client import ChunkExecutor, PolicyClient, execution_chunk
from chorus_client.executor import ThreadRequester
from chorus_client.history import ObservationHistory

from chorus.errors import ChorusError
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.team import SimTeam, tick_schedule


@dataclass(frozen=True)
class LatencyModel:
    """Per-query latency in simulated time: the server's modelled inference time plus each robot's
    network round trip, with optional uniform jitter (seeded per episode)."""

    inference_ms: float = 50.0
    network_ms: dict[str, float] = field(default_factory=dict)  # robot -> extra round-trip ms
    jitter_ms: float = 0.0

    def sample(self, robot: str, rng: np.random.Generator) -> float:
        j = rng.uniform(-self.jitter_ms, self.jitter_ms) if self.jitter_ms > 0 else 0.0
        return max(0.0, self.inference_ms + self.network_ms.get(robot, 0.0) + j)


class SimRequester(ThreadRequester):
    """A robot's requests in simulated time: the query goes to the server at once (in a thread, so
    robots querying at the same instant are batched) and its reply is released ``latency`` later."""

    def __init__(self, client: PolicyClient, robot: str, hz: float, latency: LatencyModel, rng: np.random.Generator):
        super().__init__(self._infer)
        self.client, self.robot, self.hz, self.latency, self.rng = client, robot, hz, latency, rng
        self._ready = 0
        self.server_ms: list[float] = []

    def _infer(self, obs: dict[str, Any]) -> np.ndarray:
        reply = self.client.infer(obs)
        self.server_ms.append(float(reply.get("server_timing", {}).get("infer_ms", float("nan"))))
        return np.asarray(reply["actions"], np.float32)

    def submit(self, obs: dict[str, Any], tick: int) -> None:
        self._ready = tick + math.ceil(self.latency.sample(self.robot, self.rng) / 1e3 * self.hz - 1e-9)
        super().submit(obs, tick)

    def join(self) -> None:
        """Wait for the server (the simulation does not advance meanwhile)."""
        if self._thread is not None:
            self._thread.join()

    def poll(self, tick: int) -> tuple[np.ndarray, int] | None:
        if tick < self._ready:
            return None
        self.join()
        return super().poll(tick)


@dataclass
class EpisodeReport:
    seed: int
    score: float
    outcome: dict[str, Any]
    robots: dict[str, dict[str, Any]]  # per robot: requests, chunks, held ticks, latency, server ms
    wall_s: float


def _robot_obs(handle) -> dict[str, Any]:
    o = handle.observe()
    return {"images": o["images"], "state": np.asarray(o["state"], np.float32)}


#: The client name a centralized policy serves: one controller for the whole team.
TEAM = "team"


@dataclass
class _Controller:
    """Who queries the policy: one robot (decentralized), or the whole team (centralized)."""

    executor: ChunkExecutor
    requester: ThreadRequester
    observe: Callable[[], dict[str, Any]]  # the observation a query carries
    slices: dict[str, np.ndarray]  # robot -> indices of the command that robot executes
    history: ObservationHistory | None = None  # for policies that condition on the last n observations
    last: np.ndarray | None = None  # the latest command

    def tick(self) -> None:
        if self.history is not None:
            self.history.push(self.observe())  # every tick: the history is at the control rate
            cmd = self.executor.tick(self.history.stacked)
        else:
            cmd = self.executor.tick(self.observe)
        if cmd is not None:
            self.last = cmd


def _gather(handles: dict[str, Any]) -> dict[str, Any]:
    """The centralized observation: every robot's cameras (``<robot>_<camera>``) and concatenated states."""
    images, states = {}, []
    for name, h in handles.items():
        o = h.observe()
        images |= {f"{name}_{cam}": img for cam, img in o["images"].items()}
        states.append(np.asarray(o["state"], np.float32))
    return {"images": images, "state": np.concatenate(states)}


def _gripper_dims(spec: dict[str, Any]) -> list[int]:
    """The action dims that are grippers, from a server's metadata (older servers: by their names)."""
    if "gripper_dims" in spec:
        return [int(i) for i in spec["gripper_dims"]]
    return [i for i, a in enumerate(spec["action_names"]) if a.split(".")[-1] == "gripper"]


def _team_slices(spec: dict[str, Any], names: list[str]) -> dict[str, np.ndarray]:
    """Which part of the joint action each robot executes (dims named ``<robot>.<dim>``)."""
    out = {n: np.array([i for i, a in enumerate(spec["action_names"]) if a.startswith(f"{n}.")]) for n in names}
    missing = [n for n, idx in out.items() if len(idx) == 0]
    if missing:
        raise ChorusError(f"the centralized policy has no actions for robot(s) {missing} of this task")
    return out


def run_rollout(
    task_name: str,
    connect: Callable[[str], PolicyClient],
    *,
    seed: int,
    latency: LatencyModel = LatencyModel(),
    realtime: bool = False,
    distractors: bool = False,
    image_hw: tuple[int, int] | None = None,
    execution_s: float | None = None,
    blend_s: float = 0.0,
    gripper_open_below: float = 0.0,
    perturb: str | None = None,
    scripted: tuple[str, ...] = (),
    centralized: bool = False,
    frame_sink: Callable[[SimTeam, dict[str, dict[str, np.ndarray]], float], None] | None = None,
) -> EpisodeReport:
    """One decentralized episode. ``connect(robot)`` gives that robot its own client. Cameras render at
    the size the policy was trained with (from the server's metadata) unless ``image_hw`` is given.

    ``scripted`` robots are driven by the task's scripted operator instead of a policy (the teammate
    perturbation protocol: a scripted YAM moves the book, the policy under test drives the Kinova);
    ``perturb`` selects the task's perturbation. ``centralized``: the centralized baseline instead — one
    client (``connect("team")``) gathers every robot's observation at the policy's shared rate and each
    robot executes its part of the joint action at its own ticks. ``gripper_open_below``: each executor's
    gripper dead band (``ChunkExecutor``'s ``open_below``; 0 = off)."""
    t_wall = time.perf_counter()
    clients: dict[str, PolicyClient] = {}
    team: SimTeam | None = None
    try:
        names = [p.name for p in get_task(task_name).robots()]
        unknown = sorted(set(scripted) - set(names))
        if unknown:
            raise ChorusError(f"scripted robots {unknown} are not in task '{task_name}' (robots: {names})")
        if centralized and scripted:
            raise ChorusError("a centralized policy drives the whole team; scripted teammates need decentralized runs")
        for name in [TEAM] if centralized else names:
            if name not in scripted:
                clients[name] = connect(name)
        if not clients:
            raise ChorusError("every robot is scripted: nothing to evaluate")
        if image_hw is None:
            cams = next(iter(clients.values())).spec["cameras"]
            image_hw = tuple(next(iter(cams.values())))  # type: ignore[assignment]
        task = get_task(task_name, TaskConfig(image_hw, distractors=distractors, perturb=perturb))
        team = SimTeam(task, seed=seed)
        operators = task.operators(team.world, team.rng) if scripted else {}
        controllers: dict[str, _Controller] = {}
        for cname, client in clients.items():
            spec = client.spec
            hz = float(spec["control_hz"])
            if centralized:
                slices = _team_slices(spec, names)
                initial = np.concatenate([team.world.current_action(n) for n in names])
                observe: Callable[[], dict[str, Any]] = lambda: _gather(team.handles)  # noqa: E731
            else:
                if abs(hz - team.handles[cname].control_hz) > 1e-6:
                    raise ChorusError(
                        f"robot '{cname}' runs at {team.handles[cname].control_hz:g} Hz here, "
                        f"the policy was trained at {hz:g} Hz"
                    )
                slices = {cname: np.arange(int(spec["action_dim"]))}
                initial = team.world.current_action(cname)
                observe = lambda h=team.handles[cname]: _robot_obs(h)  # noqa: E731
            req = (
                ThreadRequester(client.request)
                if realtime
                else SimRequester(client, cname, hz, latency, np.random.default_rng([seed, len(controllers)]))
            )
            n_obs = int(spec.get("n_obs_steps", 1))
            controllers[cname] = _Controller(
                ChunkExecutor(
                    req,
                    hz=hz,
                    execute=execution_chunk(hz, execution_s or task.execution_s),
                    low=spec["action_low"],
                    high=spec["action_high"],
                    expected_latency_s=(latency.inference_ms + latency.network_ms.get(cname, 0.0)) / 1e3,
                    initial=initial,
                    blend=round(blend_s * hz),
                    grippers=_gripper_dims(spec),
                    open_below=gripper_open_below,
                ),
                req,
                observe,
                slices,
                ObservationHistory(n_obs) if n_obs > 1 else None,
            )
        driver = {robot: c for c in controllers.values() for robot in c.slices}
        rates = {n: h.control_hz for n, h in team.handles.items()}
        if centralized:
            rates[TEAM] = float(clients[TEAM].spec["control_hz"])
        views = {n: h.observe()["images"] for n, h in team.handles.items()}
        t0 = time.perf_counter()
        for t, ticking in tick_schedule(rates, task.horizon_s):
            if realtime:
                time.sleep(max(0.0, t - (time.perf_counter() - t0)))
            team.advance_to(t)
            for cname in ticking:
                if cname in controllers:
                    controllers[cname].tick()
            for name in ticking:
                if name == TEAM and centralized:
                    continue
                h = team.handles[name]
                if name in scripted:
                    h.act(operators[name].action(t))  # type: ignore[attr-defined]
                elif driver[name].last is not None:
                    h.act(driver[name].last[driver[name].slices[name]])
            if not realtime:
                for c in controllers.values():  # the simulation waits for the server (simulated time)
                    if isinstance(c.requester, SimRequester):
                        c.requester.join()
            if frame_sink is not None:
                for name in ticking:
                    if name in team.handles:
                        views[name] = team.handles[name].observe()["images"]
                frame_sink(team, views, t)
        team.advance_to(task.horizon_s)
        robots = {}
        for cname, c in controllers.items():
            st, req = c.executor.stats, c.requester
            server = getattr(req, "server_ms", [])
            robots[cname] = {
                "requests": st.requests,
                "chunks": st.chunks,
                "held_ticks": st.held,
                "dropped_actions": st.dropped,
                "median_latency_ticks": float(np.median(st.latency_ticks)) if st.latency_ticks else float("nan"),
                "median_server_ms": float(np.nanmedian(server)) if server else float("nan"),
                "errors": len(req.errors),
                "first_error": req.errors[0] if req.errors else None,
            }
        return EpisodeReport(seed, team.score(), dict(task.outcome), robots, time.perf_counter() - t_wall)
    finally:
        for c in clients.values():
            c.close()
        if team is not None:
            team.close()


def mean_ci(scores: list[float]) -> tuple[float, float]:
    """Mean and the half-width of a 95% normal interval (0 for fewer than two scores)."""
    x = np.asarray(scores, float)
    if len(x) < 2:
        return float(x.mean()) if len(x) else float("nan"), 0.0
    return float(x.mean()), float(1.96 * x.std(ddof=1) / math.sqrt(len(x)))


def write_results(path: Path, meta: dict[str, Any], reports: list[EpisodeReport]) -> Path:
    import json
    from dataclasses import asdict

    mean, ci = mean_ci([r.score for r in reports])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps({**meta, "mean_score": mean, "ci95": ci, "episodes": [asdict(r) for r in reports]}, indent=2) + "\n"
    )
    return path
