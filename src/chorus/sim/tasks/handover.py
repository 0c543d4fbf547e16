"""handover (paper App. B): a YAM-like robot (30 Hz) picks a book standing on the table and holds it out;
a Kinova-like mobile manipulator (15 Hz) drives up, grasps the book beside the YAM's hand, and the YAM
lets go. The Kinova only reaches once the YAM presents the book; the YAM only releases once the
Kinova holds it.

Score: 1 = the Kinova holds the book and the YAM released it; 0.5 = the YAM holds the book and the
Kinova reached it but failed to grasp; 0 otherwise.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from chorus.sim.cue import Cue
from chorus.sim.tasks.base import TABLE_Z, Task, register_task, table_xml
from chorus.sim.teleop import GraspScript, Operator, Regrasp, off, random_style
from chorus.sim.world import RobotPlacement, SimWorld

BOOK_HALF = (0.08, 0.017, 0.11)  # x (width), y (thickness), z (height), m
#: Where the YAM presents the book's top edge: 14 cm toward the Kinova from where the book stands (at 8 cm it
#: was about where a policy's reach ended, and the policy went there first).
HANDOVER_POINT = np.array([0.0, 0.03, TABLE_Z + 0.25])
BOOK_PLACES = (-0.10, 0.0, 0.10)  # where the book stands (world x, m; ±1 cm), as the paper's three places
KINOVA_DISTANCES = (0.68, 0.78)  # the Kinova's start, m from the table's centre line (±1 cm)
PERTURB_DX = 0.10  # m the YAM moves the book sideways under perturbation ("left" = its own left, -x)
#: Unperturbed, the YAM presents the book up to this far sideways of HANDOVER_POINT (uniform per
#: episode). At one fixed point the Kinova's demonstrations always went to the same place, so no policy
#: could learn to follow the book, and Q2's shifted book was never recovered (0/20, either method).
PRESENT_SPREAD = 0.12
PERTURB_SPEED = 0.05  # m/s along that set trajectory
GRASP_DX = 0.04  # each robot grasps the top edge this far from the book's centre (YAM -x, Kinova +x)
REACH_TOL = 0.06  # the Kinova "reached" when its end effector came this close to its grasp point
REACHING = 0.25  # the YAM sees the Kinova reaching once its hand is this close to its grasp point, m
HOLD_BEFORE_RELEASE = 1.1  # s the Kinova holds the book before the YAM lets go


@register_task
class Handover(Task):
    name = "handover"
    task_text = "hand the book over"
    horizon_s = 24.0
    perturbations = ("left", "right")  # the YAM shifts the presented book sideways (paper Q2, Fig. 5)
    #: The whole 50-action chunk at the YAM's 30 Hz (half of it at the Kinova's 15 Hz): on basket_lift,
    #: plans made mid-motion were worse than the rest of the first plan (docs/demo.md).
    execution_s = 50 / 30
    #: The demonstrator's revision: what each one changed, and why, is docs/sim.md's "Demonstrator revisions".
    revision = 10
    record_tail_s = 1.0  # recordings end a second after success (the YAM would stand holding for most of them)

    def robots(self) -> list[RobotPlacement]:
        return [
            self.placement("yam", "yam/mobile", 30.0, (0.0, -0.47), math.pi / 2),
            self.placement("kinova", "kinova/mobile", 15.0, self.kinova_start, -math.pi / 2),
        ]

    def roles(self) -> dict[str, str]:
        return {"yam": "you give the book", "kinova": "you take the book"}

    def scene(self, rng: np.random.Generator) -> str:
        # The book stands at one of three places across the desk (the paper's), the Kinova drives its base up
        # to the table from one of two distances (configure_episode).
        self.book_start = (float(rng.choice(BOOK_PLACES) + rng.uniform(-0.01, 0.01)), -0.11)
        hx, hy, hz = BOOK_HALF
        extra = ""
        if self.config.distractors:  # an extra book on the table, absent from demonstrations
            ex = 0.22 if self.book_start[0] < 0.05 else -0.22
            extra = f"""
<body name="book2" pos="{ex} 0.12 {TABLE_Z + hz}"><freejoint/>
  <geom name="book2" type="box" size="{hx} {hy} {hz}" rgba="0.75 0.2 0.2 1" mass="0.25" friction="1.2 0.02 0.002"/>
</body>"""
        return f"""
{table_xml()}
<body name="book" pos="{self.book_start[0]} {self.book_start[1]} {TABLE_Z + hz + 0.001}">
  <freejoint/>
  <geom name="book" type="box" size="{hx} {hy} {hz}" rgba="0.15 0.45 0.8 1" mass="0.15" friction="1.5 0.08 0.002"
        condim="4"/>
  <geom name="book_spine" type="box" size="{hx} {hy + 0.001} 0.012" pos="0 0 {hz - 0.03}" rgba="0.95 0.9 0.85 1"
        mass="0.001" contype="0" conaffinity="0"/>
</body>
{extra}"""

    @property
    def kinova_start(self) -> tuple[float, float]:
        return getattr(self, "_kinova_start", (0.0, 0.72))

    def configure_episode(self, rng: np.random.Generator) -> None:
        # The Kinova starts at one of two distances from the table (the paper's), a few cm sideways.
        y = float(rng.choice(KINOVA_DISTANCES) + rng.uniform(-0.01, 0.01))
        self._kinova_start = (float(rng.uniform(-0.03, 0.03)), y)
        spread = 0.0 if self.config.perturb else PRESENT_SPREAD
        self._present_dx = float(rng.uniform(-spread, spread))

    @property
    def present_dx(self) -> float:
        """How far sideways (world x, m) of HANDOVER_POINT the YAM presents the book this episode."""
        return getattr(self, "_present_dx", 0.0)

    # ------------------------------------------------------------------------------------------- state
    def book(self, world: SimWorld) -> tuple[np.ndarray, np.ndarray]:
        b = world.body_id("book")
        return world.data.xpos[b].copy(), world.data.xmat[b].reshape(3, 3).copy()

    def book_speed(self, world: SimWorld) -> float:
        b = world.body_id("book")
        return float(np.linalg.norm(world.data.cvel[b][3:]))

    grasp_events: ClassVar[dict[str, str]] = {"yam": "yam_held", "kinova": "kinova_grasped"}
    retries: ClassVar[tuple[str, ...]] = ("kinova",)

    def grasp_target(self, world: SimWorld, robot: str) -> np.ndarray:
        return self.grasp_point(world, robot)

    cues: ClassVar[tuple[Cue, ...]] = (
        Cue("kinova", "book_presented", ("yam", "book"), "the YAM holds the book out at the handover point"),
        Cue("yam", "kinova_holds", ("kinova", "book"), "the Kinova has hold of the book: let go"),
        Cue(
            "kinova",
            "yam_let_go",
            ("yam",),
            "the YAM let go and drew its hand back: take the book",
            after="kinova_holds",
        ),
    )

    def cue_event(self, world: SimWorld, event: str) -> bool:
        book = {world.geom_id("book")}
        if event == "book_presented":
            ee, _ = world.controllers["yam"].ee_world(world.data)
            goal = HANDOVER_POINT + np.array([self.present_dx - GRASP_DX, 0.0, 0.0])
            return world.grasping("yam", book) and float(np.linalg.norm(ee - goal)) < 0.02
        if event == "kinova_holds":
            return world.grasping("kinova", book)
        if event == "yam_let_go":
            ee, _ = world.controllers["yam"].ee_world(world.data)
            away = float(np.linalg.norm(ee - self.grasp_point(world, "yam"))) > 0.07
            return away and not self.yam_touches(world)
        return super().cue_event(world, event)

    def yam_touches(self, world: SimWorld) -> bool:
        book = {world.geom_id("book")}
        return any(world.in_contact(world.geom_id(f"yam/finger_{s}"), book) for s in ("l", "r"))

    def grasp_point(self, world: SimWorld, robot: str) -> np.ndarray:
        """On the book's top edge, beside the teammate's hand."""
        pos, rot = self.book(world)
        dx = -GRASP_DX if robot == "yam" else GRASP_DX
        return pos + rot @ np.array([dx, 0.0, BOOK_HALF[2] - 0.025])

    def workspace_geoms(self, world: SimWorld) -> set[int]:
        return {world.geom_id("book"), world.geom_id("table")}

    def track(self, world: SimWorld) -> None:
        o = self.outcome
        book = {world.geom_id("book")}
        yam = world.grasping("yam", book)
        kin = world.grasping("kinova", book)
        yam_touch = self.yam_touches(world)
        pos, _ = self.book(world)
        off_table = not world.in_contact(world.geom_id("table"), book) and bool(pos[2] > TABLE_Z + BOOK_HALF[2] + 0.03)
        ee, _ = world.controllers["kinova"].ee_world(world.data)
        o["yam_held"] = o.get("yam_held", False) or (yam and off_table)
        o["kinova_reached"] = o.get("kinova_reached", False) or (
            float(np.linalg.norm(ee - self.grasp_point(world, "kinova"))) < REACH_TOL
        )
        o["yam_holds"] = yam and off_table
        # the Kinova's half of the last step on its own (the YAM may still hold on): with kinova_holds,
        # it says whether the Kinova's grasp or the YAM's release is missing
        kin_lifted = kin and off_table
        o["kinova_grasped"] = o.get("kinova_grasped", False) or kin_lifted
        o["kinova_holds"] = kin_lifted and not yam_touch

    def score(self) -> float:
        o = self.outcome
        if o.get("kinova_holds", False):
            return 1.0
        if o.get("yam_held", False) and o.get("kinova_reached", False):
            return 0.5
        return 0.0

    # ------------------------------------------------------------------------------------------- operators
    def operators(self, world: SimWorld, rng: np.random.Generator) -> dict[str, object]:
        yam = _YamScript(self, world, Operator(world, "yam", random_style(rng, reacts=True), rng))
        kin = _KinovaScript(self, world, Operator(world, "kinova", random_style(rng, reacts=True), rng))
        return {"yam": yam, "kinova": kin}


class _YamScript(GraspScript):
    """approach roughly above the book -> align -> descend -> settle -> close -> lift -> present at the
    handover point -> wait for the Kinova's grasp -> open -> retreat.

    The rough reach, alignment and rest of basket_lift's demonstrator (a policy's own 1-3 cm reach needs to
    have seen corrected), a slow descent (a 1.7 s chunk planned above the book ends near the bottom, so the
    close is planned from there) and a handover point away from the reach."""

    OPEN_TO = 0.0  # wide open: the book is 3.4 cm thick, the YAM opens to 7 cm
    REACH_ERROR = 0.03
    NOISY_PHASES = ("approach", "lift", "present")  # reach noise: its reach, and carrying the book out
    DWELL = 0.6
    DESCEND_SPEED = 0.08

    def __init__(self, task: Handover, world: SimWorld, op: Operator) -> None:
        self.task, self.world = task, world
        super().__init__(op)
        self.shift: float | None = None
        self._held_since: float | None = None

    def peer_reaching(self) -> bool:
        """The Kinova's hand is coming for the book (read from the world, so whatever drives the Kinova —
        its scripted operator or a policy under test — triggers the perturbation the same way)."""
        ee, _ = self.world.controllers["kinova"].ee_world(self.world.data)
        return float(np.linalg.norm(ee - self.task.grasp_point(self.world, "kinova"))) < REACHING

    def peer_holds(self, t: float) -> bool:
        """The Kinova has held the book for a moment."""
        if not self.world.grasping("kinova", {self.world.geom_id("book")}):
            self._held_since = None
            return False
        if self._held_since is None:
            self._held_since = t
        return t - self._held_since > HOLD_BEFORE_RELEASE

    def action(self, t: float) -> np.ndarray:
        op, task, w = self.op, self.task, self.world
        if self.grasp(t, task.grasp_point(w, "yam")):
            pass
        elif op.phase == "close" and op.elapsed(t) > 0.5 + op.style.pause:
            op.aim(op.goal + off(0, 0, 0.1))
            op.set_phase("lift", t)
        elif op.phase == "lift" and op.at_goal():
            op.aim(HANDOVER_POINT + off(task.present_dx - GRASP_DX, 0, 0))
            op.set_phase("present", t)
        elif op.phase == "present" and self.shift is None and task.config.perturb and self.peer_reaching():
            # Perturbation: once the Kinova starts to reach, carry the book sideways on a set trajectory.
            self.shift = -PERTURB_DX if task.config.perturb == "left" else PERTURB_DX
            op.style.speed = PERTURB_SPEED
            op.aim(op.goal + off(self.shift, 0, 0))
        elif op.phase == "present" and op.reacts("kinova_holds", self.peer_holds(t), t):
            op.grip = 0.2
            op.set_phase("release", t)
        elif op.phase == "release" and op.elapsed(t) > 0.5:
            op.aim(op.goal + off(0, -0.02, 0.06))  # up first (the fingers straddle the book), a little back: reach
            op.set_phase("retreat", t)
        elif op.phase == "retreat" and op.at_goal():
            op.aim(op.goal + off(0, -0.10, 0.0))
            op.set_phase("clear", t)
        return op.action(t)


class _KinovaScript:
    """drive up to the table -> wait until the YAM presents the book -> approach roughly above the book's free
    side -> align -> descend -> settle -> close -> hold; once the YAM let go, take the book back toward itself.

    basket_lift's grasp recipe: a first reach off by up to 3 cm and the alignment that corrects it, the
    gripper wide open (9 cm for a 3.4 cm book; at 6.3 cm a policy's 1-3 cm reach error put a finger on the
    book's edge) and a rest at the bottom before closing.

    Recording with retries (``Demonstrators.retry_share``), that share of episodes aims its first grasp at
    one of ``MISSES``, so that it closes on air: above the book's top edge, past its free edge, or short of
    its face. A close that holds nothing (the gripper shut past ``MissedGrasp.EMPTY``) is then felt: it
    opens, rises above the book and grasps again."""

    #: per axis (world x along the book, y across it toward the Kinova, z up), m from the grasp point: the
    #: first close's miss in an episode that retries. Each leaves both fingers clear of the book.
    MISSES = (
        ((0.0, 0.0), (0.0, 0.0), (0.035, 0.05)),  # above the top edge (the grasp point is 2.5 cm under it)
        ((0.06, 0.08), (0.0, 0.0), (0.0, 0.01)),  # past the free edge (4 cm beyond the grasp point)
        ((0.0, 0.0), (0.07, 0.09), (0.0, 0.01)),  # short of the face: the far finger 2.5-4.5 cm off the book
    )
    MISSING = ("approach", "align", "descend", "settle", "close")  # the phases that go for a miss
    REACH_ERROR = 0.03
    OPEN_TO = 0.0
    DWELL = 0.6
    APPROACH_Z = 0.08
    DESCEND_SPEED = 0.12

    def __init__(self, task: Handover, world: SimWorld, op: Operator) -> None:
        self.task, self.world, self.op = task, world, op
        start_y = task.kinova_start[1]
        self.drive = start_y - 0.48  # the base stops 0.48 m from the table centre
        self.miss = np.zeros(3)  # the first reach's error, drawn when the reach starts
        self.regrasp = Regrasp(op, self.MISSES, self.OPEN_TO)

    def above(self) -> np.ndarray:
        wide = self.regrasp.wide
        return self.task.grasp_point(self.world, "kinova") + off(0, 0, self.APPROACH_Z) + wide * (1, 1, 0)

    def action(self, t: float) -> np.ndarray:
        a = self._action(t)
        if self.op.phase in self.MISSING:  # the approach goes over the miss, the descent down to it
            self.regrasp.record(t, self.regrasp.wide * (1, 1, 0 if self.op.phase in ("approach", "align") else 1))
        return a

    def _action(self, t: float) -> np.ndarray:
        op, task, w = self.op, self.task, self.world
        target = task.grasp_point(w, "kinova") + self.regrasp.wide
        if op.phase == "wait" and t >= op.style.delay:
            op.base = np.array([0.0, 0.0, 0.0])
            op.base[0] = self.drive  # odometry: forward along the robot's own x
            op.hold_local = True
            op.set_phase("drive", t)
        elif op.phase == "drive" and op.elapsed(t) > 1.5 and op.sees(task, "book_presented", t):
            op.hold_local = False
            op.grip = self.OPEN_TO
            r = self.REACH_ERROR
            self.miss[:2] = np.clip(op.rng.normal(0.0, r / 2, 2), -r, r)
            self.regrasp.begin()
            first = self.above() + self.miss
            op.aim(first, via_height=first[2])
            op.set_phase("approach", t)
        elif op.phase == "approach":
            op.retarget(self.above() + self.miss)  # the book may still sway
            if op.at_goal():
                op.aim(self.above())
                op.set_phase("align", t)
        elif op.phase == "align":
            op.retarget(self.above())
            if op.at_goal(0.004) and task.book_speed(w) < 0.03:
                op.style.speed = min(op.style.speed, self.DESCEND_SPEED)
                op.aim(target)
                op.set_phase("descend", t)
        elif op.phase == "descend":
            op.retarget(target)
            if op.at_goal(0.006):
                op.set_phase("settle", t)
        elif op.phase == "settle":
            op.retarget(target)
            if op.elapsed(t) >= self.DWELL:
                op.grip = 1.0
                op.set_phase("close", t)
        elif op.phase == "close" and op.elapsed(t) > 0.5 + op.style.pause:
            if not self.regrasp.felt_empty(t):  # (the protocol's demonstrations never feel: revision 10's)
                op.set_phase("hold", t)
        elif op.phase == "reopen" and op.elapsed(t) >= Regrasp.REOPEN_S:
            up = self.above()
            op.aim(up, via_height=up[2])  # straight up first: the fingers may be beside the book
            op.set_phase("align", t)
        elif op.phase == "hold" and op.sees(task, "yam_let_go", t):
            op.style.speed = 0.08  # carry the book off gently
            op.aim(op.goal + off(0, 0.12, 0.03))
            op.set_phase("take", t)
        return op.action(t)
