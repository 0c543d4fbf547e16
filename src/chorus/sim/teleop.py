"""Scripted teleoperators: the stand-in for the human operators who recorded the paper's demonstrations.

An operator may read privileged simulator state (object poses, whether the teammate holds its end),
but it reacts to the teammate the way a person does: to what it can see or feel of the teammate and the
shared object (a task's cue events, predicates on the world, never a teammate's internal phase), a
reaction time after it happens (``Operator.reacts``). It varies like a person: its own speed, small
jitter on targets, a start delay, a reaction time. It commands the same absolute targets a policy would: base pose,
end-effector pose in the robot's mount frame, gripper.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Protocol

import numpy as np

from chorus.sim.robots import euler_to_mat
from chorus.sim.world import SimWorld

#: Gripper pointing down, fingers closing along world y (handles and book edges run along x).
DOWN_Y = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


@dataclass
class ReachNoise:
    """DART-style noise injection (Laskey et al., 2017) while an operator records: the hand is sent to the
    operator's own command plus a slowly varying offset (an Ornstein-Uhlenbeck process, ``std`` m per axis
    at rest, correlation time ``tau`` s), in the phases of a reach only, while the recording keeps the
    operator's own command. The demonstrations then show the hand off the operator's path and the command
    that brings it back: the states a policy's own reach error leads it into, labelled with the way back.
    The offset fades out over the last ``FADE`` m of each motion, so the hand still arrives where the
    script checks it (``Operator.at_goal``), and is zero outside the reach phases."""

    std: float
    rng: np.random.Generator
    tau: float = 1.0
    offset: np.ndarray = field(default_factory=partial(np.zeros, 3))

    FADE = 0.03  # m

    def step(self, dt: float, active: bool) -> np.ndarray:
        """Advance the offset by ``dt`` s and return it (world frame, m); zero, and reset, when inactive."""
        if not active:
            self.offset = np.zeros(3)
        elif dt > 0:
            a = min(dt / self.tau, 1.0)
            self.offset = self.offset * (1.0 - a) + self.std * np.sqrt(2.0 * a) * self.rng.normal(0.0, 1.0, 3)
        return self.offset


@dataclass
class WristWander:
    """A wrist that does not hold still, as a person's does not: the operator's commanded orientation turned
    by a small rotation whose roll, pitch and yaw (world axes) are slow sines, each with its own amplitude
    (uniform in [amplitude / 4, amplitude] rad, per episode), period (uniform in ``PERIODS_S``) and phase.
    A scripted operator otherwise commands one orientation to the microradian through a whole grasp and
    hold, so "the wrist exactly as demonstrated" marks the hold, and a policy whose wrist is a few mrad off
    in closed loop reads "not holding yet" (docs/experiments.md, "What decides each robot's gripper")."""

    amplitude: float  # rad, the largest angle per axis
    rng: np.random.Generator

    PERIODS_S = (1.5, 4.0)

    def __post_init__(self) -> None:
        a = float(self.amplitude)
        self._amp = self.rng.uniform(a / 4.0, a, 3)  # (3,) rad
        self._omega = 2.0 * np.pi / self.rng.uniform(*self.PERIODS_S, 3)  # (3,) rad/s
        self._phase = self.rng.uniform(0.0, 2.0 * np.pi, 3)  # (3,)

    def angles(self, t: float) -> np.ndarray:
        """(3,) roll, pitch, yaw at time ``t`` (s), rad."""
        return self._amp * np.sin(self._omega * t + self._phase)

    def rotation(self, t: float) -> np.ndarray:
        """(3, 3): the turn to apply (on the left, world frame) to the operator's orientation at ``t``."""
        return euler_to_mat(self.angles(t))


@dataclass
class MissedGrasp:
    """A demonstrator that sometimes misses its grasp and tries again, as a person does: in a ``share`` of
    episodes (drawn once per episode) a script's first close happens off its grasp point by one of the
    script's miss offsets, on air; the operator feels the empty grip (its gripper shut past ``EMPTY``),
    opens and grasps again. While it goes for the miss, the recording keeps the command the operator meant
    (the grasp point, the gripper open), so the demonstrations show what to do after a close on air and
    never a close on air to imitate."""

    share: float
    rng: np.random.Generator

    EMPTY = 0.9  # the gripper's reading (0 open, 1 shut) above which a closed grip holds nothing

    def draw(self, kinds: tuple[tuple[tuple[float, float], ...], ...]) -> np.ndarray | None:
        """This episode's miss (m, world frame): one of ``kinds`` (per axis a (low, high) range), or None for
        an episode whose first grasp holds. Always makes the same draws, so a share changes no other one."""
        miss, kind, u = self.rng.random(), int(self.rng.integers(len(kinds))), self.rng.random(3)
        if miss >= self.share:
            return None
        lo, hi = np.array(kinds[kind], np.float64).T  # (3,), (3,)
        return lo + u * (hi - lo)


#: A script's misses for ``MissedGrasp.draw``: per kind, per axis (world x, y, z) a (low, high) range, m.
Misses = tuple[tuple[tuple[float, float], ...], ...]


class Regrasp:
    """A script's side of ``MissedGrasp``: this episode's miss (``begin``, when its reach starts), the
    meant command recorded while it goes for the miss (``record``), and the felt empty grip that starts the
    next try (``felt_empty``). Without ``op.retry`` (the protocol's demonstrations) it never misses and never
    feels anything, and draws nothing."""

    REOPEN_S = 0.4  # s the gripper opens, the hand still, before it rises for the next grasp

    def __init__(self, op: Operator, misses: Misses, open_to: float) -> None:
        self.op, self.misses, self.open_to = op, misses, open_to
        self.wide = np.zeros(3)  # where the grasp is aimed off its point (a retry's miss; zero otherwise)
        self.first_wide = np.zeros(3)  # this episode's miss, kept after the retry (what tests and probes read)
        self.tries = 0  # closes on air felt and tried again

    def begin(self) -> None:
        """Draw this episode's miss (once, when the first reach starts)."""
        wide = None if self.op.retry is None or not self.misses else self.op.retry.draw(self.misses)
        self.wide = np.zeros(3) if wide is None else wide
        self.first_wide = self.wide.copy()

    def record(self, t: float, shift: np.ndarray) -> None:
        """While going for the miss (call after ``op.action``), record what the operator meant: the hand
        ``shift`` (m, world) back from where it is sent, the gripper open."""
        if self.wide.any():
            self.op.label = self.op.command(self.op.meant() - shift, self.open_to, t)

    def felt_empty(self, t: float) -> bool:
        """Whether a closed grip holds nothing (the gripper shut past ``MissedGrasp.EMPTY``) in an episode that
        retries; then the gripper opens, the aim is back on the grasp point and the phase is "reopen"."""
        op = self.op
        if op.retry is None or op.world.controllers[op.robot].gripper(op.world.data) <= MissedGrasp.EMPTY:
            return False
        self.wide = np.zeros(3)
        self.tries += 1
        op.grip = self.open_to
        op.set_phase("reopen", t)
        return True


def off(x: float, y: float, z: float) -> np.ndarray:
    """A world-frame offset (m) to add to a position."""
    return np.array([x, y, z], np.float64)


@dataclass
class Style:
    """How one operator moves in one episode."""

    speed: float  # m/s of the end effector between waypoints
    delay: float  # s before the first motion
    jitter: float  # m, noise on each waypoint
    pause: float  # s, extra dwell after a grasp
    reaction: float = 0.0  # s from seeing an event it waits for to acting on it
    felt: float = 0.0  # s from feeling one (a pull through a shared object) to acting on it


#: A person's reaction to a seen event, and to a felt one, s (drawn per episode and operator).
REACTION_S = (0.3, 0.8)
FELT_S = (0.1, 0.25)


def random_style(rng: np.random.Generator, *, extra_delay: float = 0.0, reacts: bool = False) -> Style:
    """``reacts``: also draw a reaction time (team tasks; the single-robot corpus has no one to react to,
    and keeps its random stream)."""
    style = Style(
        speed=float(rng.uniform(0.14, 0.24)),
        delay=float(rng.uniform(0.0, 0.8) + extra_delay),
        jitter=float(rng.uniform(0.0, 0.002)),
        pause=float(rng.uniform(0.2, 0.6)),
    )
    if reacts:
        style.reaction = float(rng.uniform(*REACTION_S))
        style.felt = float(rng.uniform(*FELT_S))
    return style


class HasCues(Protocol):
    def cue_event(self, world: SimWorld, event: str) -> bool: ...


@dataclass
class Operator:
    """Moves one robot's end effector toward a world-frame goal at the style's speed; phases advance on
    conditions the task's script checks each control tick."""

    world: SimWorld
    robot: str
    style: Style
    rng: np.random.Generator
    base: np.ndarray = field(default_factory=partial(np.zeros, 3))
    phase: str = "wait"
    phase_since: float = 0.0
    grip: float = 0.0
    goal: np.ndarray | None = None
    rot: np.ndarray = field(default_factory=DOWN_Y.copy)
    hold_local: bool = False  # keep the arm still relative to the base (while the base drives)
    _pos: np.ndarray | None = None
    _local: tuple[np.ndarray, np.ndarray] | None = None
    _via: np.ndarray | None = None
    _offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _last_t: float | None = None
    _seen: dict[str, float] = field(default_factory=dict)
    #: while recording with reach noise (``Demonstrators.reach_noise``): the noise, and the
    #: phases it acts in (a script's ``NOISY_PHASES``)
    noise: ReachNoise | None = None
    noisy_phases: tuple[str, ...] = ("approach",)
    #: this tick's own command where the hand was sent elsewhere (reach noise); None when they agree
    label: np.ndarray | None = None
    #: while recording with a wandering wrist (``Demonstrators.wrist_wander``): turns every
    #: commanded orientation (not the arm held still on a driving base); the command is the recorded one
    wander: WristWander | None = None
    #: while recording with retries (``Demonstrators.retry_share``): whether this episode's first
    #: grasp misses, for the scripts that can retry (``MissedGrasp``)
    retry: MissedGrasp | None = None

    def reacts(self, event: str, happening: bool, t: float, *, felt: bool = False) -> bool:
        """Whether the operator acts on ``event`` now: it was seen happening (``happening`` on this or an
        earlier tick; once seen, it stays seen) at least the style's reaction time ago (``felt``: the
        shorter reaction to something felt through a shared object)."""
        if happening and event not in self._seen:
            self._seen[event] = t
        delay = self.style.felt if felt else self.style.reaction
        return event in self._seen and t - self._seen[event] >= delay

    def sees(self, task: HasCues, event: str, t: float, *, felt: bool = False) -> bool:
        """The task's cue ``event`` (``Task.cue_event``) happened at least this operator's reaction time ago."""
        return self.reacts(event, task.cue_event(self.world, event), t, felt=felt)

    def set_phase(self, phase: str, t: float) -> None:
        self.phase, self.phase_since = phase, t

    def elapsed(self, t: float) -> float:
        return t - self.phase_since

    def aim(self, goal: np.ndarray, *, via_height: float | None = None) -> None:
        """Head for ``goal``; with ``via_height``, first straight up to that height (over obstacles)."""
        self._offset = self.rng.normal(0.0, self.style.jitter, 3)
        self.goal = np.asarray(goal, np.float64) + self._offset
        self._via = None
        if self._pos is None or self.hold_local:  # start from where the hand is now
            self._pos, _ = self.world.controllers[self.robot].ee_world(self.world.data)
        if via_height is not None and self._pos[2] < via_height - 0.01:
            self._via = np.array([self._pos[0], self._pos[1], via_height])

    def retarget(self, goal: np.ndarray) -> None:
        """Follow a moving goal (same jitter as the last ``aim``)."""
        self.goal = np.asarray(goal, np.float64) + self._offset

    def at_goal(self, tol: float = 0.01) -> bool:
        """The commanded target has arrived and the end effector is within ``tol`` of it."""
        if self.goal is None or self._pos is None or self._via is not None:
            return False
        ee, _ = self.world.controllers[self.robot].ee_world(self.world.data)
        return float(np.linalg.norm(self._pos - self.goal)) < 2e-3 and float(np.linalg.norm(ee - self.goal)) < tol

    def action(self, t: float) -> np.ndarray:
        """The command for this control tick, in the robot's own action layout: where the hand is sent.
        With reach noise that may differ from the operator's own command, which is then ``self.label``."""
        c = self.world.controllers[self.robot]
        self.label = None
        if self.hold_local:
            if self._local is None:
                self._local = c.ee_local(self.world.data)
            self._pos, self._last_t = None, t
            return self.world.codecs[self.robot].encode(self.base, *self._local, self.grip)
        self._local = None
        if self._pos is None:
            p, _ = c.ee_world(self.world.data)
            self._pos = p
            if self.goal is None:
                self.goal = p.copy()
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        target = self.goal if self._via is None else self._via
        step = target - self._pos
        dist = float(np.linalg.norm(step))
        if self._via is not None and dist < 1e-3:
            self._via = None
        max_move = self.style.speed * max(dt, 0.0)
        self._pos = target.copy() if dist <= max_move else self._pos + step * (max_move / dist)
        own = self.command(self._pos, self.grip, t)
        if self.noise is None:
            return own
        fade = float(np.clip(np.linalg.norm(self.goal - self._pos) / ReachNoise.FADE, 0.0, 1.0))
        shift = self.noise.step(dt, self.phase in self.noisy_phases) * fade
        if not shift.any():
            return own
        self.label = own
        return self.command(self._pos + shift, self.grip, t)

    def command(self, pos: np.ndarray, grip: float, t: float) -> np.ndarray:
        """The robot's action sending its hand to world point ``pos`` (m) with the gripper at ``grip``: the
        base as commanded, the orientation the operator's (wandering, where it wanders) at ``t``."""
        o, r = self.world.controllers[self.robot].base_frame(self.world.data)
        rot = self.rot if self.wander is None else self.wander.rotation(t) @ self.rot
        return self.world.codecs[self.robot].encode(self.base, r.T @ (pos - o), r.T @ rot, grip)

    def meant(self) -> np.ndarray | None:
        """Where this tick's hand command is headed on the operator's own path (its last ``action``), before
        any reach noise: the point a script shifts to record what it meant instead (``MissedGrasp``)."""
        return None if self._pos is None else self._pos.copy()


#: The phases of carrying an object by two handles, in order (teammates compare how far each got).
CARRY_PHASES = (
    "wait",
    "approach",
    "align",
    "descend",
    "settle",
    "close",
    "lift",
    "lifted",
    "carry",
    "carried",
    "lower",
    "lowered",
    "release",
    "retreat",
)


def grasp_from_above(
    op: Operator,
    t: float,
    target: np.ndarray,
    approach_z: float,
    *,
    open_to: float = 0.5,
    rough: float = 0.0,
    dwell: float = 0.0,
    descend_speed: float | None = None,
    hesitate: tuple[float, float] | None = None,
) -> bool:
    """wait (the style's delay) -> approach above ``target`` (up and over) -> [align] -> [part of the descent
    -> hesitate] -> descend -> [settle] -> close the gripper. Returns whether it changed the phase this tick
    (scripts make one transition per tick).

    ``open_to``: the gripper command while approaching (0 = fully open). ``rough`` > 0: the approach heads
    for a first estimate of the target, off by up to ``rough`` m sideways (normal, std rough / 2, clipped),
    as a person's first reach is; the "align" phase then moves sideways until the hand is right above the
    target, which is what the hand camera shows. Demonstrations made this way contain the correction a
    policy needs when its own reach is off. ``dwell`` > 0: the hand rests at the bottom ("settle") this
    many seconds before closing, so a close that a policy places a few ticks early still happens around
    the target rather than above it. ``descend_speed``: cap the style's speed (m/s) from the descent on, so
    that a fast robot's action chunk from above the target ends around the bottom rather than after the
    close. ``hesitate`` = (height m, seconds): the descent stops that high above the target, the hand held
    still with the gripper open, then goes on down: demonstrations of the state a policy stops in when its
    descent ends short (DART-style), followed by what to do there."""
    if op.phase == "wait" and t >= op.style.delay:
        op.grip = open_to
        miss = np.zeros(3)
        if rough > 0:
            miss[:2] = np.clip(op.rng.normal(0.0, rough / 2, 2), -rough, rough)
        above = target + off(0, 0, approach_z) + miss
        op.aim(above, via_height=above[2])
        op.set_phase("approach", t)
    elif op.phase == "approach" and op.at_goal() and rough > 0:
        op.aim(target + off(0, 0, approach_z))
        op.set_phase("align", t)
    elif (op.phase == "approach" and op.at_goal()) or (op.phase == "align" and op.at_goal(0.004)):
        if descend_speed is not None:
            op.style.speed = min(op.style.speed, descend_speed)
        if hesitate is not None:
            op.aim(target + off(0, 0, hesitate[0]))
            op.set_phase("part_descend", t)
        else:
            op.aim(target + off(0, 0, 0.002))
            op.set_phase("descend", t)
    elif op.phase == "part_descend" and op.at_goal(0.004):
        op.set_phase("hesitate", t)
    elif op.phase == "hesitate" and hesitate is not None and op.elapsed(t) >= hesitate[1]:
        op.aim(target + off(0, 0, 0.002))
        op.set_phase("descend", t)
    elif op.phase == "descend" and op.at_goal(0.006) and dwell > 0:
        op.set_phase("settle", t)
    elif (op.phase == "descend" and op.at_goal(0.006)) or (op.phase == "settle" and op.elapsed(t) >= dwell):
        op.grip = 1.0
        op.set_phase("close", t)
    else:
        return False
    return True


class GraspScript:
    """A scripted operator that starts with ``grasp_from_above``; the grasp's recipe is in class attributes, so
    a task's script says only how its grasp differs. ``grasp(t, target)`` makes this tick's transition."""

    APPROACH_Z: tuple[float, float] = (0.08, 0.14)  # m above the target before the descent, drawn per episode
    OPEN_TO = 0.5
    REACH_ERROR = 0.0  # ``rough``
    DWELL = 0.0
    DESCEND_SPEED: float | None = None
    #: Share of episodes whose descent stops part way (``grasp_from_above``'s ``hesitate``), and the
    #: ranges its height above the target (m) and length (s) are drawn from.
    HESITATE = 0.0
    HESITATE_Z = (0.03, 0.07)
    HESITATE_S = (0.4, 1.0)
    #: Recording with retries (``Demonstrators.retry_share``, for a robot in the task's ``retries``): the
    #: first close's miss off the grasp point (``Misses``; each leaves the fingers clear of the object), and
    #: the phases that go for it. A script that can retry calls ``regrasp.felt_empty`` when its close has had
    #: time, and ends its tick with ``act``. () for a script that never misses.
    MISSES: Misses = ()
    MISSING = ("approach", "align", "descend", "settle", "close")
    #: m above the grasp point the hand rises to after a close on air before it aligns again: clear of the
    #: object's top, and lower than an approach, so that a retry still fits the task's time
    REGRASP_Z = 0.06

    def __init__(self, op: Operator) -> None:
        self.op = op
        self.approach_z = float(op.rng.uniform(*self.APPROACH_Z))
        self.hesitate: tuple[float, float] | None = None
        if self.HESITATE > 0 and op.rng.random() < self.HESITATE:  # no draw for scripts that never hesitate
            self.hesitate = (float(op.rng.uniform(*self.HESITATE_Z)), float(op.rng.uniform(*self.HESITATE_S)))
        self.regrasp = Regrasp(op, self.MISSES, self.OPEN_TO)

    def grasp(self, t: float, target: np.ndarray) -> bool:
        op = self.op
        if op.phase == "wait" and t >= op.style.delay:
            self.regrasp.begin()
        elif op.phase == "reopen":  # felt empty: open, then straight up above the grasp point and align again
            if op.elapsed(t) < Regrasp.REOPEN_S:
                return False
            up = target + off(0, 0, min(self.approach_z, self.REGRASP_Z))
            op.aim(up, via_height=up[2])
            op.set_phase("align", t)
            return True
        return grasp_from_above(
            op,
            t,
            target + self.regrasp.wide,
            self.approach_z,
            open_to=self.OPEN_TO,
            rough=self.REACH_ERROR,
            dwell=self.DWELL,
            descend_speed=self.DESCEND_SPEED,
            hesitate=self.hesitate,
        )

    def act(self, t: float) -> np.ndarray:
        """This tick's command (``op.action``), recorded as meant while the grasp goes for a miss."""
        a = self.op.action(t)
        if self.op.phase in self.MISSING:
            self.regrasp.record(t, self.regrasp.wide)
        return a


def put_down(op: Operator, t: float, mate_lowered: bool, *, tol: float, retreat_up: float) -> bool:
    """lower (already aimed) -> lowered -> release once the teammate has lowered too -> retreat upward.
    Returns whether it changed the phase this tick."""
    if op.phase == "lower" and op.at_goal(tol):
        op.set_phase("lowered", t)
    elif op.phase == "lowered" and mate_lowered and op.elapsed(t) > 0.4:
        op.grip = 0.3
        op.set_phase("release", t)
    elif op.phase == "release" and op.elapsed(t) > 0.6:
        op.aim(op.goal + off(0, 0, retreat_up))
        op.set_phase("retreat", t)
    else:
        return False
    return True
