"""Probes of trained policies, behind `chorus eval grasps` and `chorus eval probe`. What they know of a
task comes from the task itself (``Task.grasp_events``, ``Task.grasp_target``).

- ``grasps``: rollouts logged per control tick: per robot, how often it got hold of its object and where
  its hand was relative to its grasp target on the tick it first closed, and (``trace``) the first
  episode every 0.5 s: each hand's offset, gripper command and base travel.
- ``probe``: what a robot's first plan depends on. From scenes' t = 0 observations of one robot, where its
  first chunk's last end-effector target lies, per scene (over noise draws), and how far it moves when
  every camera is blanked and when the state is blanked (set to the middle of its training range), and
  how far it follows the robot's look target (``Task.look_target``) across the scenes: the slope and
  correlation of the chunk's end on it. A policy that reads its cameras moves its plan with the scene and
  with blanked cameras; one that reads time and position off its state moves with a blanked state
  instead; one that finds its object has a slope near 1, where one that plans to where grasps happen on
  average has a slope near 0 whatever it reads. It takes a team task, or a single-robot pretraining
  skill (``probe_task``) for a base such as the tiny one, which is then told its episode's instruction.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chorus.errors import ChorusError, did_you_mean
from chorus.runtime.deployment import blank_cameras
from chorus.runtime.settings import EvalSettings
from chorus.sim.cue import Cue, CueWatch

CLOSED = 0.75  # a gripper command above this (0 open .. 1 closed) counts as "closing"
#: below this spread of its targets across scenes (sd, mm) an axis cannot say whether a hand follows them
MIN_TARGET_SPREAD_MM = 5.0
#: what a hand has hold of is read this long after its first close (the fingers have shut by then)
HELD_AFTER_S = 1.0


def checkpoints_of(arg: str | Path, robots: list[str]) -> str | dict[str, str]:
    """A checkpoint directory as it is, or a harness ``models.json``'s ``{robot: checkpoint}``."""
    path = Path(arg)
    if path.suffix != ".json":
        return str(arg)
    try:
        named = json.loads(path.read_text())["robots"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ChorusError(f"{arg} is not a harness models.json with a 'robots' map ({e})") from None
    missing = [r for r in robots if r not in named and "team" not in named]
    if missing:
        raise ChorusError(f"{arg} names no checkpoint for {', '.join(missing)} (it has {', '.join(named)})")
    return {r: str(c) for r, c in named.items()}


@dataclass
class RobotGrasps:
    event: str
    grasped: int = 0
    closes: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (t, hand - target m) of first closes
    #: the cue this robot's first close should wait for (``--close-cue``)
    cue: str | None = None
    #: per episode: scene, distractors, grasped, first close (s), hand - target there (mm) and the target
    #: itself (world, mm), the geoms both fingers touch HELD_AFTER_S later (``World.held``), when the cue
    #: fired (s); None where it did not happen. The cue, follow and held lines and the JSON (``--out``) are
    #: read from these.
    rows: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"event": self.event, "grasped": self.grasped, "cue": self.cue, "episodes": self.rows}

    def follow_line(self, name: str) -> str | None:
        """Across scenes, does the hand close where its target is? Per horizontal axis, the least-squares
        slope of the hand's position at its first close on the target's: 1 where the hand follows the
        target, 0 where it closes at one place whatever the scene. None below 3 closes with a target."""
        rows = [r for r in self.rows if r.get("target_mm") is not None and r.get("hand_minus_target_mm") is not None]
        if len(rows) < 3:
            return None
        target = np.array([r["target_mm"] for r in rows])  # (N, 3) mm, world
        hand = target + np.array([r["hand_minus_target_mm"] for r in rows])  # (N, 3) mm
        parts = []
        for axis, name_ in ((0, "x"), (1, "y")):
            spread = float(target[:, axis].std())
            if spread < MIN_TARGET_SPREAD_MM:
                parts.append(f"{name_} n/a (targets within {spread:.0f} mm sd)")
                continue
            slope = round(float(np.polyfit(target[:, axis], hand[:, axis], 1)[0]), 2) + 0.0  # no "-0.00"
            parts.append(f"{name_} {slope:.2f} (targets {spread:.0f} mm sd)")
        return (
            f"{name}: hand at its first close against its target across scenes, slope {', '.join(parts)} over "
            f"{len(rows)} closes (1: it closes where the target is; 0: at one place whatever the scene)"
        )

    def held_line(self, name: str) -> str | None:
        """What the fingers had hold of ``HELD_AFTER_S`` after each first close: a count per geom (the
        geoms a hand touched together joined by "+"), "nothing" where they touched no one thing."""
        held = [r["held_after_close"] for r in self.rows if r.get("held_after_close") is not None]
        if not held:
            return None
        counts: dict[str, int] = {}
        for geoms in held:
            key = " + ".join(geoms) if geoms else "nothing"
            counts[key] = counts.get(key, 0) + 1
        parts = ", ".join(f"{k} {n}" for k, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
        return f"{name}: {HELD_AFTER_S:g} s after its first close both fingers touch {parts} (of {len(held)} closes)"

    def cue_line(self, name: str) -> str | None:
        if self.cue is None:
            return None
        closed = [r for r in self.rows if r["first_close_s"] is not None]
        # per first close, cue to close (s; negative: it closed first; None: the cue never came)
        leads = [None if r["cue_s"] is None else r["first_close_s"] - r["cue_s"] for r in closed]
        never = sum(lead is None for lead in leads)
        early = [lead for lead in leads if lead is not None and lead < 0]
        timed = [lead for lead in leads if lead is not None]
        median = f"{np.median(timed):+.1f} s" if timed else "n/a"
        came = [r["cue_s"] for r in self.rows if r["cue_s"] is not None]
        at = f"{np.median(came):.1f} s" if came else "n/a"
        return (
            f"{name}: first close before its cue {self.cue} in {len(early) + never} of {len(leads)} closes "
            f"({never} where the cue never came); close - cue {median} (median over the {len(timed)} with both); "
            f"the cue came at {at} (median over the {len(came)} of {len(self.rows)} episodes where it came)"
        )


@dataclass
class GraspReport:
    episodes: int
    robots: dict[str, RobotGrasps]
    scores: list[float]
    trace: list[str]
    #: every outcome event of the task (scripted robots' included) -> in how many episodes it happened
    events: dict[str, int] = field(default_factory=dict)

    def lines(self) -> list[str]:
        out = []
        for name, r in self.robots.items():
            offs = np.array([o for _, o in r.closes]) * 1000 if r.closes else np.full((1, 3), np.nan)
            t = np.median([t for t, _ in r.closes]) if r.closes else float("nan")
            cue = r.cue_line(name)
            out.append(
                f"{name}: {r.event} {r.grasped}/{self.episodes}; first close at {t:.1f} s (median), hand - target "
                f"x {np.median(offs[:, 0]):+.0f} (|x| {np.median(np.abs(offs[:, 0])):.0f}), "
                f"y {np.median(offs[:, 1]):+.0f} (|y| {np.median(np.abs(offs[:, 1])):.0f}), "
                f"z {np.median(offs[:, 2]):+.0f} mm (medians over {len(r.closes)} closes; sign: the side of the "
                "target, world axes)"
            )
            if cue is not None:
                out.append(cue)
            for extra in (r.follow_line(name), r.held_line(name)):
                if extra is not None:
                    out.append(extra)
        if self.events:
            counts = ", ".join(f"{e} {n}/{self.episodes}" for e, n in sorted(self.events.items()))
            out.append(f"events: {counts}")
        full = sum(1 for s in self.scores if s >= 1.0)
        out.append(f"success {full}/{self.episodes}; mean half-credit score {np.mean(self.scores):.2f}")
        return out + self.trace

    def to_json(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "scores": self.scores,
            "events": self.events,
            "robots": {name: r.to_json() for name, r in self.robots.items()},
        }


def check_close_cue(task_name: str, robots: list[str], close_cue: tuple[str, str]) -> Cue:
    """The task's cue (``Task.cues``) ``(robot, event)`` names, for a robot the policy drives."""
    from chorus.sim.tasks import get_task

    robot, event = close_cue
    if robot not in robots:
        raise ChorusError(f"--close-cue: '{robot}' is not a robot the policy drives here ({', '.join(robots)})")
    own = {c.event: c for c in get_task(task_name).cues if c.robot == robot}
    if event not in own:
        raise ChorusError(
            f"--close-cue: task '{task_name}' declares no cue '{event}' for {robot}"
            f"{did_you_mean(event, list(own))}; its cues for {robot}: {', '.join(own) or 'none'}"
        )
    return own[event]


def grasps(
    checkpoint: str | Path,
    task_name: str,
    settings: EvalSettings,
    *,
    trace: bool = False,
    close_cue: tuple[str, str] | None = None,
) -> GraspReport:
    """Roll ``checkpoint`` out on ``settings``' scenes and log every robot's hand against its grasp target;
    with ``close_cue`` (robot, event), also when that robot's first close came against its cue's event
    (``Task.cue_event``, read from the world: did it wait for what it should wait for?)."""
    from chorus.eval.methods import method_of_checkpoint
    from chorus.runtime.evaluate import serve_checkpoints
    from chorus.runtime.rollout import run_rollout
    from chorus.sim.tasks import get_task

    task0 = get_task(task_name)
    if not task0.grasp_events:
        raise ChorusError(f"task '{task_name}' declares no grasp events")
    robots = [r for r in task0.grasp_events if r not in settings.scripted]
    cue = check_close_cue(task_name, robots, close_cue) if close_cue is not None else None
    ckpts = checkpoints_of(checkpoint, robots)
    method = method_of_checkpoint(next(iter(ckpts.values())) if isinstance(ckpts, dict) else ckpts)
    report = GraspReport(settings.episodes, {r: RobotGrasps(task0.grasp_events[r]) for r in robots}, [], [])
    if cue is not None:
        report.robots[cue.robot].cue = cue.event

    def load(path: str):
        return method.load(path, noise_scale=settings.noise_scale)

    with serve_checkpoints(ckpts, load) as connect:
        for i, (seed, distractors) in enumerate(settings.scenes()):
            log: dict[str, list[tuple[float, np.ndarray, float, np.ndarray, np.ndarray]]] = {r: [] for r in robots}
            watch = CueWatch([cue] if cue is not None else [])  # when the close cue fires in this episode
            closed_at: dict[str, float] = {}  # robot -> its first close (s)
            held: dict[str, list[str]] = {}  # robot -> what its fingers touch HELD_AFTER_S after it

            def sink(team, _views, t, log=log, watch=watch, closed_at=closed_at, held=held) -> None:
                w, task = team.world, team.task
                watch.update(task, w, t)
                for r in robots:
                    ee, _ = w.controllers[r].ee_world(w.data)
                    grip = float(w.targets[r][3])  # the commanded gripper, 0 open .. 1 closed
                    if grip > CLOSED:
                        closed_at.setdefault(r, t)
                    if r in closed_at and r not in held and t >= closed_at[r] + HELD_AFTER_S - 1e-9:
                        with w.lock:
                            held[r] = w.held(r)
                    base = w.data.xpos[w.controllers[r].base_body][:2].copy()
                    target = task.grasp_target(w, r)
                    log[r].append((t, ee - target, grip, base, target))

            torch.manual_seed(seed)  # the same policy noise for every checkpoint on this scene
            rep = run_rollout(task_name, connect, settings, seed=seed, distractors=distractors,
                              deployment=method.deployment, frame_sink=sink)  # fmt: skip
            report.scores.append(rep.score)
            for event, happened in rep.outcome.items():
                report.events[event] = report.events.get(event, 0) + bool(happened)
            if trace and i == 0:
                report.trace = trace_lines(log)
            for r in robots:
                g = report.robots[r]
                g.grasped += bool(rep.outcome.get(g.event))
                fired = watch.fired.get(cue) if g.cue is not None else None
                at = next((entry for entry in log[r] if entry[2] > CLOSED), None)  # the first close's tick
                close = None if at is None else (at[0], at[1])
                g.rows.append({
                    "scene": seed,
                    "distractors": distractors,
                    "grasped": bool(rep.outcome.get(g.event)),
                    "first_close_s": None if close is None else float(close[0]),
                    "hand_minus_target_mm": None if close is None else [float(v) * 1000 for v in close[1]],
                    "target_mm": None if at is None else [float(v) * 1000 for v in at[4]],
                    "held_after_close": held.get(r),  # None: no close, or the episode ended first
                    "cue_s": None if fired is None else float(fired),
                })  # fmt: skip
                if close is not None:
                    g.closes.append(close)
    return report


def trace_lines(log: dict[str, list]) -> list[str]:
    """Every 0.5 s of an episode: each robot's hand - target (mm), gripper command (fraction of its range)
    and how far its base has moved from its start (mm, world x y)."""
    out = ["t (s)  " + "  ".join(f"{r}: dx dy dz (mm) grip [base dx dy]" for r in log)]
    end = max(row[0] for row in next(iter(log.values())))
    for m in np.arange(0.0, end + 1e-9, 0.5):
        cols = []
        for rows in log.values():
            _, off, grip, base, _ = min(rows, key=lambda row, m=m: abs(row[0] - m))
            moved = (base - rows[0][3]) * 1000
            cols.append(
                " ".join(f"{v:+5.0f}" for v in off * 1000) + f" {grip:4.2f} [{moved[0]:+4.0f} {moved[1]:+4.0f}]"
            )
        out.append(f"{m:5.1f}  " + "   ".join(cols))
    return out


# ------------------------------------------------------------------------------------------------ probe
@dataclass
class ProbeReport:
    scenes: list[int]
    ends: np.ndarray  # (scenes, draws, 2): the chunk's last ee (x, y) target, m
    blank_cameras: np.ndarray  # (scenes,) how far the mean end moves with every camera blanked, m
    blank_state: np.ndarray  # (scenes,) ... with the state set to the middle of its training range, m
    #: (scenes, 2) the robot's look target at t = 0 (``Task.look_target``: its grasp target in the frame of
    #: its end-effector actions), x and y, m; None for a task without one
    targets: np.ndarray | None = None

    @property
    def follows(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Per axis (x, y), the slope and correlation of the mean chunk end on the look target across scenes
        (slope 1: the plan moves with the target as far as the target moves); None without a target, under
        three scenes or where the target does not move."""
        if self.targets is None or len(self.scenes) < 3:
            return None
        t, e = self.targets, self.ends.mean(1)  # (S, 2), (S, 2)
        dt, de = t - t.mean(0), e - e.mean(0)
        var_t, var_e = (dt**2).sum(0), (de**2).sum(0)
        if np.any(var_t < 1e-12):
            return None
        cov = (dt * de).sum(0)
        corr = np.where(var_e > 0, cov / np.sqrt(var_t * np.maximum(var_e, 1e-30)), 0.0)
        return cov / var_t, corr

    @property
    def across(self) -> np.ndarray:
        """Spread of the per-scene mean ends across scenes (x, y), m."""
        return self.ends.mean(1).std(0)

    @property
    def within(self) -> np.ndarray:
        """Mean spread over noise draws within a scene (x, y), m."""
        return self.ends.std(1).mean(0)

    def lines(self) -> list[str]:
        out = []
        for i, seed in enumerate(self.scenes):
            e = self.ends[i]
            out.append(
                f"scene {seed}: chunk end x, y = {np.round(e.mean(0), 3)} m (std over draws "
                f"{np.round(e.std(0), 3)}); blank cameras move it {self.blank_cameras[i] * 100:.1f} cm, "
                f"blank state {self.blank_state[i] * 100:.1f} cm"
            )
        out.append(
            f"across scenes: std of the means {np.round(self.across, 3)} m; within a scene "
            f"{np.round(self.within, 3)} m; blank cameras move it {self.blank_cameras.mean() * 100:.1f} cm, "
            "a blank state "
            f"{self.blank_state.mean() * 100:.1f} cm on average"
        )
        if self.targets is not None:
            spread = np.round(self.targets.std(0), 3)
            follows = self.follows
            if follows is None:
                out.append(f"its look target spreads {spread} m across these scenes: too few or too still to fit")
            else:
                gain, corr = follows
                out.append(
                    f"follows its look target (spread {spread} m): slope x {gain[0]:.2f}, y {gain[1]:.2f} "
                    f"(correlation {corr[0]:.2f}, {corr[1]:.2f}); a plan that ends on the target reads 1"
                )
        return out


def probe(
    policy: Any, task_name: str, robot: str, *, scenes: int = 6, seed: int = 1000, draws: int = 8, scene: Any = None
) -> ProbeReport:
    """``policy``: a loaded :class:`chorus.policy.Policy`; ``scene``: a pretraining skill's
    :class:`chorus.sim.solo_scene.SoloScene`. See the module's docstring."""
    from chorus.sim.pretrain import SoloTask
    from chorus.sim.tasks import TaskConfig
    from chorus.sim.team import SimTeam

    if robot not in policy.robots:
        raise ChorusError(f"the policy knows no robot '{robot}' (robots: {sorted(policy.robots)})")
    spec = policy.robots[robot].spec
    names = list(spec.action_names)
    if "ee_x" not in names or "ee_y" not in names:
        raise ChorusError(f"robot '{robot}' has no ee_x/ee_y action dims to probe (its dims: {names})")
    xy = [names.index("ee_x"), names.index("ee_y")]
    stats = policy.stats[robot].state
    middle = ((stats.q01 + stats.q99) / 2).astype(np.float32)  # normalised to ~0: no time, no position
    cam = spec.cameras[0]
    seeds = list(range(seed, seed + scenes))
    ends, blank_cam, blank_state, targets = [], [], [], []
    for s in seeds:
        task = probe_task(task_name, robot, TaskConfig((cam.height, cam.width)), scene)
        team = SimTeam(task, seed=s)
        try:
            if robot not in team.handles:
                raise ChorusError(f"task '{task_name}' has no robot '{robot}' (robots: {sorted(team.handles)})")
            obs = team.handles[robot].observe()
            target = team.task.look_target(team.world, robot)  # (3,) or None
        finally:
            team.close()
        if target is not None:
            targets.append(np.asarray(target, np.float64)[:2])
        query = {"images": obs["images"], "state": np.asarray(obs["state"], np.float32)}
        if isinstance(task, SoloTask):  # a single-robot policy is told its episode's instruction
            query["task"] = task.task_text
        dark = blank_cameras(query)
        still = {**query, "state": middle}
        e = _chunk_ends(policy.infer, robot, query, draws, xy)
        ends.append(e)
        for blanked, out in ((dark, blank_cam), (still, blank_state)):
            moved = e.mean(0) - _chunk_ends(policy.infer, robot, blanked, draws, xy).mean(0)
            out.append(float(np.linalg.norm(moved)))
    looked = np.stack(targets) if len(targets) == len(seeds) else None
    return ProbeReport(seeds, np.stack(ends), np.array(blank_cam), np.array(blank_state), looked)


def probe_task(task_name: str, robot: str, config: Any = None, scene: Any = None) -> Any:
    """A team task by name, or a single-robot pretraining skill (``reach``, ``pick_place``, ``push``,
    ``drawer``) for the embodiment ``robot`` (``kinova``, ``arx``, ``yam``) in ``scene`` (a
    :class:`chorus.sim.solo_scene.SoloScene`; a team task refuses one other than the default)."""
    from chorus.sim.pretrain import EMBODIMENTS, FAMILIES, SoloTask
    from chorus.sim.solo_scene import SoloScene
    from chorus.sim.tasks import get_task

    if task_name in FAMILIES:
        if robot not in EMBODIMENTS:
            kinds = ", ".join(EMBODIMENTS)
            raise ChorusError(f"the pretraining task '{task_name}' takes an embodiment as its robot: {kinds}")
        return SoloTask(robot, task_name, config, scene)
    if scene is not None and scene != SoloScene():
        raise ChorusError(f"--scene.* sets a pretraining skill's scenes; the team task '{task_name}' has its own")
    try:
        return get_task(task_name, config)
    except ChorusError as err:
        raise ChorusError(f"{err} (or a pretraining task: {', '.join(FAMILIES)})") from None


def _chunk_ends(infer: Callable, robot: str, query: dict, draws: int, xy: list[int]) -> np.ndarray:
    """(draws, 2): the last action's (x, y) of ``draws`` chunks, torch seeded 0..draws-1 (every scene and
    every blanking meets the same noise)."""
    out = []
    for k in range(draws):
        torch.manual_seed(k)
        out.append(np.asarray(infer(robot, query))[-1, xy])  # (H, D) -> (2,)
    return np.stack(out)
