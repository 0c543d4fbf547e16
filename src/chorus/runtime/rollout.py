"""Rollouts in simulation: every controller its own client, executor and clock.

Under the decentralized deployment each robot reads only its own observation from the simulated
team, queries the policy server through its own ``PolicyClient`` (the robot-side package), and runs its
chunks at its own rate with its own ``ChunkExecutor``. Nothing passes between robots. Other deployments
(the centralized baseline's) bring their own controllers (``chorus.runtime.deployment``); this loop
runs them alike.

Simulated time (the default): the simulation waits while the server computes, and a reply becomes
usable ``inference_ms + network latency (+ jitter)`` of *simulated* time after its query, so a result
does not depend on how fast this machine is. Queries issued at the same simulated instant travel
concurrently, so the server batches them. ``realtime`` runs against the wall clock instead: the
simulation keeps pace with real time and every latency is what it really is.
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
from chorus.runtime.deployment import DECENTRALIZED, Deployment, blank_cameras
from chorus.runtime.settings import EvalSettings, LatencyModel
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.team import SimTeam, tick_schedule

__all__ = ["EpisodeReport", "LatencyModel", "run_rollout"]


class SimRequester(ThreadRequester):
    """A controller's requests in simulated time: the query goes to the server at once (in a thread, so
    robots querying at the same instant are batched) and its reply is released ``latency`` later (the
    slowest of the robots whose observations it carries; ``LatencyModel.delay_s``). ``start_s``: the
    simulated time of the controller's tick 0."""

    def __init__(
        self,
        client: PolicyClient,
        robots: tuple[str, ...],
        hz: float,
        latency: LatencyModel,
        rng: np.random.Generator,
        start_s: float = 0.0,
    ):
        super().__init__(self._infer)
        self.client, self.robots, self.hz, self.latency, self.rng = client, robots, hz, latency, rng
        self.start_s = start_s
        self._ready = 0
        self.server_ms: list[float] = []

    def _infer(self, obs: dict[str, Any]) -> np.ndarray:
        reply = self.client.infer(obs)
        self.server_ms.append(float(reply.get("server_timing", {}).get("infer_ms", float("nan"))))
        return np.asarray(reply["actions"], np.float32)

    def submit(self, obs: dict[str, Any], tick: int) -> None:
        delay = self.latency.delay_s(self.robots, self.start_s + tick / self.hz, self.rng)
        self._ready = tick + math.ceil(delay * self.hz - 1e-9)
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
    robots: dict[str, dict[str, Any]]  # per controller: requests, chunks, held ticks, latency, server ms
    wall_s: float
    distractors: bool = False


@dataclass
class _Controller:
    """One querying controller of the team (a robot, or the whole team under a centralized deployment)."""

    executor: ChunkExecutor
    requester: ThreadRequester
    observe: Callable[[], dict[str, Any]]  # the observation a query carries
    slices: dict[str, np.ndarray]  # robot -> indices of the command that robot executes
    history: ObservationHistory | None = None  # for policies that condition on the last n observations
    last: np.ndarray | None = None  # the latest command
    start_s: float = 0.0  # the controller holds still until this simulated time
    commands: list[np.ndarray] = field(default_factory=list)  # one per executor tick (NaN before the first)

    def tick(self, t: float) -> None:
        if t < self.start_s - 1e-9:
            return
        if self.history is not None:
            self.history.push(self.observe())  # every tick: the history is at the control rate
            cmd = self.executor.tick(self.history.stacked)
        else:
            cmd = self.executor.tick(self.observe)
        if cmd is not None:
            self.last = cmd
        self.commands.append(self.last if self.last is not None else np.full(len(self.executor.low), np.nan))


def boundary_jumps(
    commands: list[np.ndarray], switch_ticks: list[int], low: np.ndarray, high: np.ndarray, grippers: list[int]
) -> dict[str, list[float]]:
    """At each tick where a new chunk took over: the jump in commanded position (largest over the
    non-gripper dims, as a fraction of each dim's range) and the acceleration spike (the second
    difference, likewise); and the same jump on every other tick, for scale."""
    if len(commands) < 3:
        return {"switch_jump": [], "switch_accel": [], "other_jump": []}
    c = np.stack(commands).astype(np.float64)  # (T, A)
    arm = np.setdiff1d(np.arange(c.shape[1]), np.asarray(grippers, int))
    span = np.maximum(np.asarray(high, np.float64) - np.asarray(low, np.float64), 1e-9)[arm]
    x = c[:, arm] / span
    jump = np.r_[np.nan, np.abs(np.diff(x, axis=0)).max(axis=1)]  # jump[k]: tick k - 1 -> k
    accel = np.r_[np.nan, np.abs(x[2:] - 2 * x[1:-1] + x[:-2]).max(axis=1), np.nan]
    switches = [k for k in switch_ticks if 1 <= k < len(c) - 1 and np.isfinite(accel[k])]
    others = np.setdiff1d(np.arange(1, len(c)), switches)
    others = others[np.isfinite(jump[others])]
    return {
        "switch_jump": [float(jump[k]) for k in switches],
        "switch_accel": [float(accel[k]) for k in switches],
        "other_jump": [float(np.median(jump[others]))] if len(others) else [],
    }


def gripper_dims(spec: dict[str, Any]) -> list[int]:
    """The action dims that are grippers, from a server's metadata (older servers: by their names)."""
    if "gripper_dims" in spec:
        return [int(i) for i in spec["gripper_dims"]]
    return [i for i, a in enumerate(spec["action_names"]) if a.split(".")[-1] == "gripper"]


def run_rollout(
    task_name: str,
    connect: Callable[[str], PolicyClient],
    settings: EvalSettings,
    *,
    seed: int,
    distractors: bool = False,
    deployment: Deployment = DECENTRALIZED,
    image_hw: tuple[int, int] | None = None,
    frame_sink: Callable[[SimTeam, dict[str, dict[str, np.ndarray]], float], None] | None = None,
) -> EpisodeReport:
    """One episode at scene ``seed``. ``connect(name)`` gives a controller its own client; ``deployment``
    says which controllers there are (default: one per robot). Cameras render at the size the policy was
    trained with (from the server's metadata) unless ``image_hw`` is given. ``settings.scripted`` robots
    are driven by the task's scripted operator instead of a policy (the teammate perturbation protocol:
    a scripted YAM moves the book, the policy under test drives the Kinova)."""
    t_wall = time.perf_counter()
    s = settings
    clients: dict[str, PolicyClient] = {}
    team: SimTeam | None = None
    try:
        names = [p.name for p in get_task(task_name).robots()]
        unknown = sorted(set(s.scripted) - set(names))
        if unknown:
            raise ChorusError(f"scripted robots {unknown} are not in task '{task_name}' (robots: {names})")
        named = {*s.start_delay_s, *([s.latency.stall_robot] if s.latency.stall_robot is not None else [])}
        if named - set(names):
            raise ChorusError(f"robots {sorted(named - set(names))} (start delay, stall) are not in task "
                              f"'{task_name}' (robots: {names})")  # fmt: skip
        driven = [n for n in names if n not in s.scripted]
        if not driven:
            raise ChorusError("every robot is scripted: nothing to evaluate")
        if set(s.blind) - set(driven):
            raise ChorusError(f"--blind {sorted(set(s.blind) - set(driven))}: blanks a policy's cameras, and "
                              f"the policy drives only {driven} here (scripted operators do not look)")  # fmt: skip
        for cname in deployment.clients(driven):
            clients[cname] = connect(cname)
            if s.stitch == "rtc" and "stitching" not in clients[cname].metadata:
                raise ChorusError(f"the server for {cname} does not take real-time chunking queries "
                                  "(a diffusion policy?): use --stitch none or blend")  # fmt: skip
        if image_hw is None:
            cams = next(iter(clients.values())).spec["cameras"]
            image_hw = tuple(next(iter(cams.values())))  # type: ignore[assignment]
        task = get_task(task_name, TaskConfig(image_hw, distractors=distractors, perturb=s.perturb))
        team = SimTeam(task, seed=seed)
        operators = task.operators(team.world, team.rng) if s.scripted else {}
        controllers: dict[str, _Controller] = {}
        for cname, client in clients.items():
            spec = client.spec
            plan = deployment.plan(cname, spec, team, driven)
            members = tuple(plan.slices)  # the robots whose observations its queries carry
            observe = plan.observe
            if set(members) & set(s.blind):
                if len(members) > 1:
                    raise ChorusError("--blind blanks one robot's own cameras: it needs a decentralized "
                                      f"deployment, and '{cname}' queries for {list(members)}")  # fmt: skip
                observe = lambda f=plan.observe: blank_cameras(f())  # noqa: E731 (bound now, not at the loop's end)
            start_s = max((s.start_delay_s.get(m, 0.0) for m in members), default=0.0)
            rng = np.random.default_rng([seed, len(controllers)])
            req = (
                ThreadRequester(client.request)
                if s.realtime
                else SimRequester(client, members, plan.hz, s.latency, rng, start_s=start_s)
            )
            n_obs = int(spec.get("n_obs_steps", 1))
            lat = s.latency
            controllers[cname] = _Controller(
                ChunkExecutor(
                    req,
                    hz=plan.hz,
                    execute=execution_chunk(plan.hz, s.execution_s or task.execution_s),
                    low=spec["action_low"],
                    high=spec["action_high"],
                    expected_latency_s=(lat.inference_ms + lat.network_ms.get(cname, 0.0)) / 1e3,
                    initial=plan.initial,
                    blend=round(s.blend_s * plan.hz),
                    grippers=gripper_dims(spec),
                    open_below=s.gripper_open_below,
                    stitch=s.stitch,
                ),
                req,
                observe,
                plan.slices,
                ObservationHistory(n_obs) if n_obs > 1 else None,
                start_s=start_s,
            )
        driver = {robot: c for c in controllers.values() for robot in c.slices}
        missing = sorted(set(driven) - set(driver))
        if missing:
            raise ChorusError(f"the deployment drives no controller for robot(s) {missing}")
        rates = {n: h.control_hz for n, h in team.handles.items()}
        rates |= {cname: c.executor.hz for cname, c in controllers.items() if cname not in rates}
        views = {n: h.observe()["images"] for n, h in team.handles.items()}
        t0 = time.perf_counter()
        for t, ticking in tick_schedule(rates, task.horizon_s):
            if s.realtime:
                time.sleep(max(0.0, t - (time.perf_counter() - t0)))
            team.advance_to(t)
            for cname in ticking:
                if cname in controllers:
                    controllers[cname].tick(t)
            for name in ticking:
                if name not in team.handles:
                    continue  # a team controller's tick: its robots act at their own ticks
                h = team.handles[name]
                if name in s.scripted:
                    if t >= s.start_delay_s.get(name, 0.0) - 1e-9:  # a late scripted teammate holds until then
                        h.act(operators[name].action(t))  # type: ignore[attr-defined]
                elif driver[name].last is not None:
                    h.act(driver[name].last[driver[name].slices[name]])
            if not s.realtime:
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
                **boundary_jumps(
                    c.commands, st.switch_ticks, c.executor.low, c.executor.high, c.executor.grippers.tolist()
                ),
            }
        outcome = dict(task.outcome)
        return EpisodeReport(seed, team.score(), outcome, robots, time.perf_counter() - t_wall, distractors)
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
