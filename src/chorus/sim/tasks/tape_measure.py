"""tape_measure (paper App. B): a YAM-like robot (30 Hz) picks a tape measure up from the desk and holds
it; a Kinova-like mobile manipulator (15 Hz) takes the blade's end tab and pulls the tape out. The
blade runs out of the case on a slide joint with a return spring and friction, so the tape only
extends while the YAM holds the case against the pull.

Score: 1 = the Kinova pulled the blade out past PULL_SUCCESS; 0.5 = the YAM grasped the tape and the
Kinova began to reach for it; 0 otherwise.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from chorus.sim.cue import Cue
from chorus.sim.tasks.base import TABLE_Z, Task, register_task, table_xml
from chorus.sim.teleop import GraspScript, Operator, Regrasp, off, random_style
from chorus.sim.world import RobotPlacement, SimWorld

CASE_HALF = (0.035, 0.02, 0.035)  # x, y (thickness, across the YAM's fingers), z
TAB_HALF = (0.018, 0.008, 0.012)
PULL_SUCCESS = 0.10  # m of blade out of the case
HOLD_UP = 0.25  # the YAM lifts the case this far straight up and holds it there, m
REACH_TOL = 0.08
#: Where the case lies (x, y ranges on the desk): anywhere in the YAM's half of the desk, as the paper's tape
#: lay anywhere on it.
START_X = (-0.12, 0.12)
START_Y = (-0.14, -0.06)
#: Gripper pointing down, fingers closing along world x (the tab is pulled along y).
DOWN_X = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


@register_task
class TapeMeasure(Task):
    name = "tape_measure"
    task_text = "pull out the tape measure"
    horizon_s = 20.0
    #: The whole 50-action chunk at the YAM's 30 Hz (half of it at the Kinova's 15 Hz): on basket_lift,
    #: plans made mid-motion were worse than the rest of the first plan (docs/demo.md).
    execution_s = 50 / 30
    #: The demonstrator's revision: what each one changed, and why, is docs/sim.md's "Demonstrator
    #: revisions" (8 was tried and undone).
    revision = 9
    record_tail_s = 1.0  # recordings end a second after success (the YAM would stand holding for most of them)

    def robots(self) -> list[RobotPlacement]:
        return [
            self.placement("yam", "yam/mobile", 30.0, (0.0, -0.47), math.pi / 2),
            self.placement("kinova", "kinova/mobile", 15.0, (0.0, 0.48), -math.pi / 2),
        ]

    def roles(self) -> dict[str, str]:
        return {"yam": "you hold the tape measure", "kinova": "you pull the tape out"}

    def scene(self, rng: np.random.Generator) -> str:
        self.start = (float(rng.uniform(*START_X)), float(rng.uniform(*START_Y)))
        cx, cy, cz = CASE_HALF
        tx, ty, tz = TAB_HALF
        clutter = ""
        if self.config.distractors:  # objects the diffusion baselines confused with the tape
            for i, (dx, rgba) in enumerate(((-0.2, "0.9 0.75 0.1 1"), (0.2, "0.2 0.2 0.25 1"))):
                x = self.start[0] + dx if abs(self.start[0] + dx) < 0.35 else self.start[0] - dx
                clutter += f"""
<body name="clutter{i}" pos="{x} -0.05 {TABLE_Z + 0.03}"><freejoint/>
  <geom type="box" size="0.03 0.03 0.03" rgba="{rgba}" mass="0.1"/></body>"""
        return f"""
{table_xml()}
<geom name="frame" type="box" size="0.12 0.01 0.09" pos="0.25 0.15 {TABLE_Z + 0.09}" rgba="0.5 0.3 0.2 1"/>
<body name="tape" pos="{self.start[0]} {self.start[1]} {TABLE_Z + cz + 0.001}">
  <freejoint/>
  <geom name="tape_case" type="box" size="{cx} {cy} {cz}" rgba="0.95 0.75 0.05 1" mass="0.12"
        friction="1.5 0.08 0.002" condim="4"/>
  <body name="blade" pos="0 {cy} {-cz + tz + 0.004}">
    <joint name="blade" type="slide" axis="0 1 0" range="0 0.35" stiffness="8" springref="0" damping="1.5"
           frictionloss="0.1"/>
    <geom name="blade" type="box" size="0.012 0.009 0.002" pos="0 0.009 0" rgba="0.85 0.85 0.8 1" mass="0.005"
          contype="0" conaffinity="0"/>
    <geom name="tape_tab" type="box" size="{tx} {ty} {tz}" pos="0 {ty + 0.016} 0" rgba="0.15 0.15 0.15 1"
          mass="0.01" friction="1.6 0.08 0.002" condim="4"/>
  </body>
</body>
{clutter}"""

    # ------------------------------------------------------------------------------------------- state
    def extension(self, world: SimWorld) -> float:
        j = world.model.joint("blade")
        return float(world.data.qpos[j.qposadr[0]])

    def case_pos(self, world: SimWorld) -> np.ndarray:
        return world.data.xpos[world.body_id("tape")].copy()

    def tab_pos(self, world: SimWorld) -> np.ndarray:
        return world.data.geom_xpos[world.geom_id("tape_tab")].copy()

    grasp_events: ClassVar[dict[str, str]] = {"yam": "yam_grasped", "kinova": "pulled"}

    def grasp_target(self, world: SimWorld, robot: str) -> np.ndarray:
        return self.grasp_point(world, robot)

    cues: ClassVar[tuple[Cue, ...]] = (
        Cue("kinova", "case_held_up", ("yam", "tape"), "the YAM holds the case up: take the tab and pull"),
    )

    def cue_event(self, world: SimWorld, event: str) -> bool:
        if event == "case_held_up":
            up = float(self.case_pos(world)[2]) - (TABLE_Z + CASE_HALF[2])
            return world.grasping("yam", {world.geom_id("tape_case")}) and up > HOLD_UP - 0.02
        return super().cue_event(world, event)

    def grasp_point(self, world: SimWorld, robot: str) -> np.ndarray:
        """Where a robot's grasp goes: the YAM's 3 cm under the case's top, the Kinova's on the tab."""
        if robot == "yam":
            return self.case_pos(world) + off(0, 0, CASE_HALF[2] - 0.03)
        return self.tab_pos(world)

    def workspace_geoms(self, world: SimWorld) -> set[int]:
        return {world.geom_id("tape_case"), world.geom_id("tape_tab"), world.geom_id("table")}

    def track(self, world: SimWorld) -> None:
        o = self.outcome
        case = {world.geom_id("tape_case")}
        yam = world.grasping("yam", case) and bool(self.case_pos(world)[2] > TABLE_Z + CASE_HALF[2] + 0.02)
        ee, _ = world.controllers["kinova"].ee_world(world.data)
        o["yam_grasped"] = o.get("yam_grasped", False) or yam
        o["kinova_reached"] = o.get("kinova_reached", False) or bool(
            np.linalg.norm(ee - self.tab_pos(world)) < REACH_TOL
        )
        o["pulled"] = o.get("pulled", False) or self.extension(world) > PULL_SUCCESS

    def score(self) -> float:
        o = self.outcome
        if o.get("pulled", False):
            return 1.0
        if o.get("yam_grasped", False) and o.get("kinova_reached", False):
            return 0.5
        return 0.0

    # ------------------------------------------------------------------------------------------- operators
    retries: ClassVar[tuple[str, ...]] = ("yam", "kinova")

    def operators(self, world: SimWorld, rng: np.random.Generator) -> dict[str, object]:
        yam = _YamScript(self, world, Operator(world, "yam", random_style(rng, reacts=True), rng))
        kin = _KinovaScript(self, world, Operator(world, "kinova", random_style(rng, reacts=True), rng))
        kin.op.rot = DOWN_X.copy()
        return {"yam": yam, "kinova": kin}


class _YamScript(GraspScript):
    """approach roughly above the case -> align -> descend slowly -> settle -> close -> lift straight up -> hold
    until the Kinova is done pulling.

    The rough reach, alignment and rest of basket_lift's demonstrator; the case is held straight above where
    it lay, and the descent is slow enough that a 50-action chunk (1.7 s at 30 Hz) planned above the case
    ends near the bottom, so the close is planned from there; the hold is 25 cm up, at least 11 cm over any
    approach (a policy reads the phase from the hand's height)."""

    OPEN_TO = 0.0
    REACH_ERROR = 0.03
    DWELL = 0.6
    DESCEND_SPEED = 0.08
    #: Above the grasp before the descent, m: at least 11 cm under the hold height.
    APPROACH_Z = (0.08, 0.12)
    #: A retry's first close (world x along the case, y across it toward the tab's side, z up; m from the
    #: grasp point, 3 cm under the case's top): above the top (the fingertips 1.6 cm under the hand's
    #: point), past either end (the fingers 1.4 cm wide) or behind its back face (away from the blade).
    MISSES = (
        ((0.0, 0.0), (0.0, 0.0), (0.055, 0.07)),
        ((0.065, 0.08), (0.0, 0.0), (0.0, 0.01)),
        ((-0.08, -0.065), (0.0, 0.0), (0.0, 0.01)),
        ((0.0, 0.0), (-0.09, -0.075), (0.0, 0.01)),
    )

    def __init__(self, task: TapeMeasure, world: SimWorld, op: Operator) -> None:
        self.task, self.world = task, world
        super().__init__(op)

    def action(self, t: float) -> np.ndarray:
        op, task, w = self.op, self.task, self.world
        grasp = task.grasp_point(w, "yam")
        if self.grasp(t, grasp):
            pass
        elif op.phase == "close" and op.elapsed(t) > 0.5 + op.style.pause:
            if not self.regrasp.felt_empty(t):
                op.aim(op.goal + off(0, 0, HOLD_UP))
                op.set_phase("lift", t)
        elif op.phase == "lift" and op.at_goal():
            op.set_phase("hold", t)
        return self.act(t)


class _KinovaScript:
    """wait until the YAM holds the tape up -> approach above the tab -> descend -> close -> pull back
    toward itself.

    Recording with retries (``Demonstrators.retry_share``), that share of episodes aims its first grasp at
    one of ``MISSES`` and closes on air; it feels the empty grip, opens, rises above the tab and grasps
    again."""

    PULL = 0.16
    OPEN_TO = 0.0
    #: A retry's first close (world x across the tab, the fingers' closing axis; y along the pull; z up; m
    #: from the grasp point): above the tab (the fingertips 2 cm under the hand's point), past its end toward
    #: the Kinova (the fingers 1.4 cm wide), or beside it with both fingers on one side (9 cm apart).
    MISSES = (
        ((0.0, 0.0), (0.0, 0.0), (0.045, 0.06)),
        ((0.0, 0.0), (0.04, 0.06), (0.0, 0.01)),
        ((0.075, 0.09), (0.0, 0.0), (0.0, 0.01)),
        ((-0.09, -0.075), (0.0, 0.0), (0.0, 0.01)),
    )
    MISSING = ("approach", "descend", "close")

    def __init__(self, task: TapeMeasure, world: SimWorld, op: Operator) -> None:
        self.task, self.world, self.op = task, world, op
        self.regrasp = Regrasp(op, self.MISSES, self.OPEN_TO)

    def action(self, t: float) -> np.ndarray:
        op, task, w = self.op, self.task, self.world
        tab = task.tab_pos(w) + self.regrasp.wide
        if op.phase == "wait" and t >= op.style.delay and op.sees(task, "case_held_up", t):
            self.regrasp.begin()
            tab = task.tab_pos(w) + self.regrasp.wide
            op.grip = self.OPEN_TO
            op.aim(tab + off(0, 0, 0.08), via_height=tab[2] + 0.08)
            op.set_phase("approach", t)
        elif op.phase == "approach":
            op.retarget(tab + off(0, 0, 0.08))
            if op.at_goal():
                op.style.speed = min(op.style.speed, 0.12)
                op.aim(tab + off(0, 0, 0.002))
                op.set_phase("descend", t)
        elif op.phase == "descend":
            op.retarget(tab + off(0, 0, 0.002))
            if op.at_goal(0.006):
                op.grip = 1.0
                op.set_phase("close", t)
        elif op.phase == "close" and op.elapsed(t) > 0.5 + op.style.pause:
            if not self.regrasp.felt_empty(t):
                op.style.speed = 0.06  # pull steadily against the spring
                op.aim(op.goal + off(0, self.PULL, 0.0))
                op.set_phase("pull", t)
        elif op.phase == "reopen" and op.elapsed(t) >= Regrasp.REOPEN_S:
            up = tab + off(0, 0, 0.08)
            op.aim(up, via_height=up[2])  # straight up first: the fingers may be beside the tab
            op.set_phase("approach", t)
        a = op.action(t)
        if op.phase in self.MISSING:
            self.regrasp.record(t, self.regrasp.wide)
        return a
