"""How trained policies are evaluated in simulation: one frozen settings object, from the command line
(`chorus rollout`, `chorus experiment`, `chorus demo` hand it to tyro as it is) to every executor.

Its defaults are the evaluation the reports measure, so that a user gets what the reports say:
deterministic sampling (``noise_scale`` 0: each observation's deterministic chunk) and the gripper dead
band (``gripper_open_below`` 0.5), chosen on the evidence in docs/experiments.md ("The canonical
evaluation") before the protocol's cells ran; standard sampling and no band are ablations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from chorus_client.executor import DEFAULT_OPEN_BELOW

from chorus.errors import ChorusError
from chorus.policy import DEFAULT_NOISE_SCALE, check_noise_scale

#: Gripper commands below this fraction of the gripper's range go out fully open (ChunkExecutor's
#: ``open_below``): a policy's "open" is rarely exactly open, and a robot reading its own part-closed
#: gripper back took that for a grasp under way (docs/experiments.md).
DEFAULT_GRIPPER_BAND = DEFAULT_OPEN_BELOW  # 0.5, the robot-side executor's default too
EVAL_SEED = 1000  # clean evaluation scenes: seeds 1000.. (demonstrations use 0..)
DISTRACTOR_SEED = 2000  # scenes with distractors: seeds 2000..


@dataclass(frozen=True)
class LatencyModel:
    """Per-query latency in simulated time: the server's modelled inference time plus each robot's
    network round trip, with optional uniform jitter (seeded per episode), and optionally one robot's
    link stalled for a while. A query that gathers several robots' observations (the centralized
    baseline's) is as late as its latest member: each member's round trip is drawn, the largest counts."""

    inference_ms: float = 50.0
    network_ms: dict[str, float] = field(default_factory=dict)  # robot -> extra round trip, ms
    jitter_ms: float = 0.0  # uniform +- on every query, drawn per member
    stall_robot: str | None = None  # this robot's link is down from stall_at_s for stall_s seconds
    stall_at_s: float = 0.0
    stall_s: float = 0.0

    def sample_members(self, robots: tuple[str, ...], rng: np.random.Generator) -> float:
        """ms from a query of these robots' observations to its reply (the slowest member's)."""
        worst = 0.0
        for robot in robots:
            j = rng.uniform(-self.jitter_ms, self.jitter_ms) if self.jitter_ms > 0 else 0.0
            worst = max(worst, self.network_ms.get(robot, 0.0) + j)
        return max(0.0, self.inference_ms + worst)

    def delay_s(self, robots: tuple[str, ...], sent_s: float, rng: np.random.Generator) -> float:
        """Seconds from a query sent at ``sent_s`` (simulated) to its answer. A query in flight while a
        member's link is down is answered only a full round trip after the link is back."""
        lat = self.sample_members(robots, rng) / 1e3
        if self.stall_robot in robots and self.stall_s > 0:
            down, up = self.stall_at_s, self.stall_at_s + self.stall_s
            if sent_s < up and sent_s + lat > down:
                return up + lat - sent_s
        return lat


@dataclass(frozen=True)
class EvalSettings:
    """Episodes and scenes, latency, chunk execution, sampling: everything an evaluation depends on
    besides the policy and the task. Scenes are paired: episode i of every method is the same scene."""

    episodes: int = 30  # per evaluation (a cell of the experiments)
    seed: int = EVAL_SEED  # first clean scene; clean scenes are seed, seed + 1, ...
    #: of the episodes, this share has distractors (evaluation clutter absent from the demonstrations,
    #: the paper's third), at scenes distractor_seed, distractor_seed + 1, ...
    distractor_share: float = 1 / 3
    distractor_seed: int = DISTRACTOR_SEED
    latency: LatencyModel = field(default_factory=LatencyModel)
    realtime: bool = False  # against the wall clock (latencies are then the real ones)
    execution_s: float | None = None  # seconds of each chunk executed; default: the task's (paper App. B)
    blend_s: float = 0.0  # cross-fade each new chunk into the old one's plan over this many seconds
    gripper_open_below: float = DEFAULT_GRIPPER_BAND  # the gripper dead band (0: off)
    noise_scale: float = DEFAULT_NOISE_SCALE  # the sampler's starting noise (1: π0.5's sampling; 0: deterministic)
    perturb: str | None = None  # the task's teammate perturbation (handover: left, right, both)
    scripted: tuple[str, ...] = ()  # robots driven by the task's scripted operator (the perturbation protocol)
    #: how a new chunk joins the running one: none, blend (over blend_s), rtc (real-time chunking)
    stitch: Literal["none", "blend", "rtc"] = "none"
    #: robot -> seconds after the episode's start at which it starts (its controller, or its scripted
    #: operator, holds until then; a controller that gathers several robots starts with the last of them)
    start_delay_s: dict[str, float] = field(default_factory=dict)
    #: robots whose cameras every query of their policy carries blanked (zeros, as ``chorus eval probe``
    #: blanks them): a closed-loop probe of what the policy does without its eyes, its state unchanged
    blind: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_eval_settings(self)

    @property
    def distractor_episodes(self) -> int:
        return round(self.episodes * self.distractor_share)

    def scenes(self) -> list[tuple[int, bool]]:
        """(seed, with distractors) of every episode, clean scenes first."""
        n_dis = self.distractor_episodes
        clean = [(self.seed + i, False) for i in range(self.episodes - n_dis)]
        return clean + [(self.distractor_seed + i, True) for i in range(n_dis)]


def check_eval_settings(s: EvalSettings) -> None:
    """One-line errors for settings that cannot be run."""
    if s.episodes < 1:
        raise ChorusError(f"--episodes must be at least 1, got {s.episodes}")
    if not 0.0 <= s.distractor_share <= 1.0:
        raise ChorusError(f"--distractor-share is a fraction in [0, 1], got {s.distractor_share}")
    if not 0.0 <= s.gripper_open_below < 1.0:
        raise ChorusError(f"--gripper-open-below is a fraction in [0, 1), got {s.gripper_open_below}")
    if s.blend_s < 0:
        raise ChorusError(f"--blend-s must be >= 0 seconds, got {s.blend_s}")
    if (s.stitch == "blend") != (s.blend_s > 0):
        raise ChorusError("--stitch blend goes with --blend-s > 0 (and --blend-s > 0 with --stitch blend)")
    if any(not (math.isfinite(v) and v >= 0) for v in s.start_delay_s.values()):
        raise ChorusError("--start-delay-s values must be finite seconds >= 0")
    if s.latency.stall_s < 0 or s.latency.stall_at_s < 0 or not math.isfinite(s.latency.stall_s + s.latency.stall_at_s):
        raise ChorusError("--stall-at-s and --stall-s must be finite seconds >= 0")
    if s.latency.stall_s > 0 and s.latency.stall_robot is None:
        raise ChorusError("--stall-s needs --stall-robot: whose link goes down")
    if s.execution_s is not None and not s.execution_s > 0:
        raise ChorusError(f"--execution-s must be > 0 seconds, got {s.execution_s}")
    lat = s.latency
    if not (lat.inference_ms >= 0 and lat.jitter_ms >= 0 and all(v >= 0 for v in lat.network_ms.values())):
        raise ChorusError("latencies must be >= 0 ms")
    if not all(math.isfinite(v) for v in (lat.inference_ms, lat.jitter_ms, *lat.network_ms.values())):
        raise ChorusError("latencies must be finite")
    check_noise_scale(s.noise_scale)


#: Settings added after cells were first cached (EvalSettings' and LatencyModel's field names).
LATER_FIELDS = ("stitch", "start_delay_s", "blind")
LATER_LATENCY_FIELDS = ("stall_robot", "stall_at_s", "stall_s")


def _plain(s: EvalSettings) -> dict:
    """Every setting as a plain JSON value (tuples as sorted or ordered lists, dicts sorted)."""
    import dataclasses

    d = dataclasses.asdict(s)
    d["scripted"] = list(s.scripted)
    d["latency"]["network_ms"] = dict(sorted(s.latency.network_ms.items()))
    d["start_delay_s"] = dict(sorted(s.start_delay_s.items()))
    d["blind"] = sorted(s.blind)
    return d


def settings_key(s: EvalSettings) -> dict:
    """The settings as plain JSON values (what a cached evaluation is keyed by)."""
    d, defaults = _plain(s), _plain(EvalSettings())
    # Settings added after cells were first cached are keyed only when they differ from their default,
    # so that adding one does not orphan every cell measured without it.
    for name in LATER_FIELDS:
        if d[name] == defaults[name]:
            del d[name]
    for name in LATER_LATENCY_FIELDS:
        if d["latency"][name] == defaults["latency"][name]:
            del d["latency"][name]
    return d
