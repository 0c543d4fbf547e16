"""three_robot_transport (paper §4 Q4, App. B): a Kinova-like mobile manipulator (15 Hz) and two YAM-like
mobile manipulators with their bases (10-DoF, 30 Hz). A wall with a doorway splits the floor into two
rooms; a hinged door closes the doorway. The Kinova pushes the door open by its handle, lets go and
steps aside out of the doorway. Meanwhile YAM-1 and YAM-2 grasp the two handles of a laundry basket on
the floor and lift it; once the Kinova has cleared the doorway they carry it through into the other
room, YAM-1 backing through first, and put it down there.

The two things that make it hard, as in the paper: YAM-1 faces away from the door and has no
rear-facing camera, so it cannot see the Kinova clear the doorway and must start when YAM-2 starts;
and just before the door frame YAM-2 stops and re-centres itself on the doorway (the team starts off
the doorway's axis), so YAM-1 must pause with it or pull the basket out of YAM-2's grip.

Score: 1 = the door was opened, the Kinova cleared the doorway, both YAMs grasped their handles and
the basket rests upright entirely inside the other room, with no collision (robot-robot, robot-wall or
door frame, YAM-door) at any time; 0 otherwise.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from chorus.sim.cue import Cue
from chorus.sim.tasks.base import Task, basket_xml, register_task
from chorus.sim.teleop import CARRY_PHASES, DOWN_Y, GraspScript, Operator, grasp_from_above, off, put_down, random_style
from chorus.sim.world import RobotPlacement, SimWorld

WALL_Y = 1.10  # the wall's centre line, m; the start room is y < WALL_Y, the other room beyond
WALL_HALF_T = 0.03  # half thickness
WALL_H = 1.0
DOOR_HALF = 0.40  # the doorway spans x in [-DOOR_HALF, DOOR_HALF]
DOOR_PANEL = 0.79  # door width (hinged at x = +DOOR_HALF, swinging into the other room)
DOOR_HALF_T = 0.015
HANDLE_R = 0.28  # handle bar centre from the hinge, along the panel
HANDLE_OUT = 0.07  # handle bar centre off the panel's start-room face
HANDLE_Z = 0.60
OPEN_ANGLE = 1.5  # rad the Kinova pushes the door to (86°)
DOOR_OPENED = 1.2  # rad: counts as opened
KINOVA_START = (0.12, 0.70)
KINOVA_PUSH_IN = 0.10  # m the Kinova drives toward the door while pushing (its reach)
KINOVA_ASIDE = 0.75  # the Kinova steps aside to x = +0.75 (its base right of the doorway)
KINOVA_CLEAR_X = 0.55  # the doorway is clear once the Kinova's base is past this x

BASKET_HALF = (0.14, 0.10, 0.07)  # bottom half extents x, y; wall half height
BASKET_HANDLE_OUT = 0.06
BASKET_HANDLE_Z = 0.12
BASKET_Y = -0.40  # basket centre at start (varies by ±2 cm)
YAM_GAP = 0.42  # each YAM's base centre from the basket centre, along y
LIFT = 0.22  # m the YAMs raise the basket
CARRY = 1.90  # m the team drives through the doorway
CARRY_SPEED = 0.15  # m/s of both bases
ADJUST_AT = WALL_Y - WALL_HALF_T - 0.30  # YAM-2 re-centres when its chassis front reaches this y
CHASSIS_FRONT = 0.22  # chassis half length along the robot's x


def door_frame(theta: float) -> tuple[np.ndarray, np.ndarray]:
    """World position of the hinge and the door's rotation (about -z by ``theta``: it swings into the far room)."""
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.array([DOOR_HALF, WALL_Y, 0.0]), rot


def handle_at(theta: float) -> tuple[np.ndarray, np.ndarray]:
    """The door handle bar's centre (world) and the Kinova's hand rotation holding it, at door angle ``theta``."""
    hinge, rot = door_frame(theta)
    return hinge + rot @ np.array([-HANDLE_R, -HANDLE_OUT, HANDLE_Z]), rot @ DOWN_Y


@register_task
class ThreeRobotTransport(Task):
    name = "three_robot_transport"
    task_text = "open the door and carry the basket into the other room"
    horizon_s = 36.0
    #: The demonstrator's revision: what each one changed, and why, is docs/sim.md's "Demonstrator revisions".
    revision = 4
    overview = ((-2.3, 0.55, 2.3), (0.0, 0.65, 0.25))  # from the side: the wall edge-on, both rooms in view

    def configure_episode(self, rng: np.random.Generator) -> None:
        # The YAMs start (with the basket) a few cm off the doorway's axis, left or right.
        self._x0 = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.03, 0.06))

    @property
    def x0(self) -> float:
        return getattr(self, "_x0", 0.04)

    def robots(self) -> list[RobotPlacement]:
        return [
            self.placement("kinova", "kinova/mobile", 15.0, KINOVA_START, math.pi / 2),
            self.placement("yam1", "yam/mobile", 30.0, (self.x0, BASKET_Y + YAM_GAP), -math.pi / 2),
            self.placement("yam2", "yam/mobile", 30.0, (self.x0, BASKET_Y - YAM_GAP), math.pi / 2),
        ]

    def roles(self) -> dict[str, str]:
        return {
            "kinova": "you open the door",
            "yam1": "you are YAM-1 and back through the doorway first",
            "yam2": "you are YAM-2 and follow facing the doorway",
        }

    def watches(self, robot: str, team: list[str]) -> list[str]:
        # The operators watch what they work with: each YAM its basket partner; the Kinova the door.
        return {"yam1": ["yam2"], "yam2": ["yam1"]}.get(robot, [])

    def scene(self, rng: np.random.Generator) -> str:
        bx = self.x0 + float(rng.uniform(-0.02, 0.02))
        by = BASKET_Y + float(rng.uniform(-0.02, 0.02))
        self.start = (bx, by)
        side = (3.0 - DOOR_HALF) / 2
        clutter = ""
        if self.config.distractors:  # clothes in the basket and a chair in the start room
            clutter = f"""
<body name="cloth" pos="{bx} {by} 0.03"><freejoint/>
  <geom type="box" size="0.06 0.045 0.01" rgba="0.8 0.2 0.6 1" mass="0.02"/></body>
<geom name="chair" type="box" size="0.18 0.18 0.22" pos="-0.85 0.2 0.22" rgba="0.3 0.5 0.3 1"/>"""
        hw = DOOR_PANEL / 2
        return f"""
<geom name="wall_l" type="box" size="{side} {WALL_HALF_T} {WALL_H / 2}" pos="{-DOOR_HALF - side} {WALL_Y} {WALL_H / 2}"
      rgba="0.9 0.88 0.8 1"/>
<geom name="wall_r" type="box" size="{side} {WALL_HALF_T} {WALL_H / 2}" pos="{DOOR_HALF + side} {WALL_Y} {WALL_H / 2}"
      rgba="0.9 0.88 0.8 1"/>
<geom name="rug" type="box" size="0.45 0.35 0.002" pos="0 {WALL_Y + 0.75} 0.002" rgba="0.35 0.45 0.7 1"
      contype="0" conaffinity="0"/>
<!-- the panel touches robot bodies only (its hinge edge would rub the jamb) -->
<body name="door" pos="{DOOR_HALF} {WALL_Y} 0">
  <joint name="door" type="hinge" axis="0 0 -1" range="0 1.75" damping="3" frictionloss="0.3" armature="0.05"/>
  <geom name="door" type="box" size="{hw} {DOOR_HALF_T} 0.45" pos="{-hw - 0.005} 0 0.47" rgba="0.55 0.35 0.2 1"
        mass="4" contype="4" conaffinity="2"/>
  <geom name="door_handle" type="box" size="0.05 0.011 0.011" pos="{-HANDLE_R} {-HANDLE_OUT} {HANDLE_Z}"
        rgba="0.8 0.8 0.85 1" mass="0.05" friction="1.5 0.02 0.002" condim="4"/>
  <geom type="box" size="0.008 {(HANDLE_OUT - DOOR_HALF_T) / 2} 0.008"
        pos="{-HANDLE_R + 0.045} {-(HANDLE_OUT + DOOR_HALF_T) / 2} {HANDLE_Z}" rgba="0.8 0.8 0.85 1" mass="0.01"/>
  <geom type="box" size="0.008 {(HANDLE_OUT - DOOR_HALF_T) / 2} 0.008"
        pos="{-HANDLE_R - 0.045} {-(HANDLE_OUT + DOOR_HALF_T) / 2} {HANDLE_Z}" rgba="0.8 0.8 0.85 1" mass="0.01"/>
</body>
{
            basket_xml(
                (bx, by, 0.01),
                BASKET_HALF,
                handles=("handle_yam2", "handle_yam1"),
                handle_out=BASKET_HANDLE_OUT,
                handle_z=BASKET_HANDLE_Z,
                bottom_mass=0.3,
            )
        }
{clutter}"""

    # ------------------------------------------------------------------------------------------- state
    def door_angle(self, world: SimWorld) -> float:
        return float(world.data.qpos[world.model.joint("door").qposadr[0]])

    def handle_geom(self, world: SimWorld, robot: str) -> int:
        return world.geom_id(f"handle_{robot}")

    grasp_events: ClassVar[dict[str, str]] = {"kinova": "door_opened", "yam1": "yam1_grasped", "yam2": "yam2_grasped"}

    def grasp_target(self, world: SimWorld, robot: str) -> np.ndarray:
        """The YAMs' basket handles; the Kinova's door handle (its "grasp" is the door opened)."""
        return self.door_handle_pos(world) if robot == "kinova" else self.handle_pos(world, robot)

    def handle_pos(self, world: SimWorld, robot: str) -> np.ndarray:
        return world.data.geom_xpos[self.handle_geom(world, robot)].copy()

    cues: ClassVar[tuple[Cue, ...]] = (
        Cue("yam1", "yam2_holds", ("yam2", "basket"), "YAM-2 has hold of its handle: lift together"),
        Cue("yam2", "yam1_holds", ("yam1", "basket"), "YAM-1 has hold of its handle: lift together"),
        Cue("yam2", "doorway_clear", ("kinova", "door"), "the door is open and the Kinova stepped aside: carry"),
        Cue("yam1", "carry_started", ("yam2", "basket"), "YAM-2 drives off with the basket: back through"),
        Cue("yam1", "basket_up", ("yam2",), "the basket is up at both ends"),
        Cue("yam2", "basket_up", ("yam1",), "the basket is up at both ends"),
        Cue("yam2", "basket_arrived", ("yam1",), "the basket is in the far room: lower it"),
        Cue("yam1", "basket_down", ("yam2",), "the basket rests on the floor: let go", after="basket_arrived"),
        Cue("yam2", "basket_down", ("yam1",), "the basket rests on the floor: let go", after="basket_arrived"),
    )

    def cue_event(self, world: SimWorld, event: str) -> bool:
        if event in ("yam1_holds", "yam2_holds"):
            r = event.removesuffix("_holds")
            return world.grasping(r, {self.handle_geom(world, r)})
        if event == "doorway_clear":
            aside = float(self.base_xy(world, "kinova")[0]) > KINOVA_ASIDE - 0.02
            return self.door_angle(world) >= DOOR_OPENED and aside
        if event == "carry_started":  # felt by YAM-1 as the basket pulling at its hand
            return float(self.basket(world)[0][1]) - self.start[1] > 0.01
        if event in ("basket_up", "basket_arrived", "basket_down"):
            pos, rot = self.basket(world)
            level = bool(rot[2, 2] > 0.99)
            if event == "basket_up":
                return level and float(pos[2]) > 0.01 + LIFT - 0.03
            if event == "basket_arrived":
                return float(pos[1]) - self.start[1] > CARRY - 0.08
            return level and float(pos[2]) < 0.016
        return super().cue_event(world, event)

    def door_handle_pos(self, world: SimWorld) -> np.ndarray:
        return world.data.geom_xpos[world.geom_id("door_handle")].copy()

    def basket(self, world: SimWorld) -> tuple[np.ndarray, np.ndarray]:
        b = world.body_id("basket")
        return world.data.xpos[b].copy(), world.data.xmat[b].reshape(3, 3).copy()

    def base_xy(self, world: SimWorld, robot: str) -> np.ndarray:
        return world.data.xpos[world.body_id(f"{robot}/base")][:2].copy()

    def workspace_geoms(self, world: SimWorld) -> set[int]:
        names = ("basket_bottom", "basket_wall_n", "basket_wall_s", "handle_yam1", "handle_yam2", "door", "door_handle")
        return {world.geom_id(n) for n in names}

    def delivered(self, world: SimWorld) -> bool:
        """Resting upright on the floor with its whole footprint beyond the wall."""
        pos, rot = self.basket(world)
        hx, hy, _ = BASKET_HALF
        corners = pos[:2] + np.array([[sx * hx, sy * hy] for sx in (-1, 1) for sy in (-1, 1)]) @ rot[:2, :2].T
        beyond = bool(corners[:, 1].min() > WALL_Y + WALL_HALF_T)
        return beyond and bool(rot[2, 2] > 0.95) and bool(pos[2] < 0.03)

    def collisions(self, world: SimWorld) -> list[tuple[str, str]]:
        """Robot-robot, robot-wall (the door frame), and YAM-door overlaps now. The Kinova works the door."""
        hits = world.collisions(static=("wall_l", "wall_r", "door"))
        return [(a, b) for a, b in hits if not (b == "door" and a == "kinova")]

    def track(self, world: SimWorld) -> None:
        o = self.outcome
        o["door_opened"] = o.get("door_opened", False) or self.door_angle(world) >= DOOR_OPENED
        o["kinova_cleared"] = o.get("kinova_cleared", False) or (
            o["door_opened"] and float(self.base_xy(world, "kinova")[0]) >= KINOVA_CLEAR_X
        )
        for r in ("yam1", "yam2"):
            held = world.grasping(r, {self.handle_geom(world, r)})
            o[f"{r}_grasped"] = o.get(f"{r}_grasped", False) or held
        o["delivered"] = self.delivered(world)
        if not o.get("collision", False):  # recorded as False until the first one, so counts show 0 of N
            o["collision"] = bool(self.collisions(world))

    def score(self) -> float:
        o = self.outcome
        needed = ("door_opened", "kinova_cleared", "yam1_grasped", "yam2_grasped", "delivered")
        return 1.0 if all(o.get(k, False) for k in needed) and not o.get("collision", False) else 0.0

    # ------------------------------------------------------------------------------------------- operators
    def operators(self, world: SimWorld, rng: np.random.Generator) -> dict[str, object]:
        kin = _DoorScript(self, world, Operator(world, "kinova", random_style(rng, reacts=True), rng))
        yam2 = _CarryScript(self, world, Operator(world, "yam2", random_style(rng, reacts=True), rng), "yam1")
        yam1 = _CarryScript(self, world, Operator(world, "yam1", random_style(rng, reacts=True), rng), "yam2")
        return {"kinova": kin, "yam1": yam1, "yam2": yam2}


def _ramp(now: float, goal: float, step: float) -> float:
    return goal if abs(goal - now) <= step else now + math.copysign(step, goal - now)


class _DoorScript:
    """approach above the handle -> descend -> close -> push the door open along its arc -> release ->
    raise the hand -> stow the arm -> step aside (base) -> clear."""

    PUSH_RATE = 0.3  # rad/s

    def __init__(self, task: ThreeRobotTransport, world: SimWorld, op: Operator) -> None:
        self.task, self.world, self.op = task, world, op
        self.theta = 0.0
        self._t: float | None = None

    def action(self, t: float) -> np.ndarray:
        op, task, w = self.op, self.task, self.world
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        c = _CarryScript  # the same grasp recipe as the YAMs'
        if grasp_from_above(op, t, handle_at(0.0)[0], 0.09, open_to=c.OPEN_TO, rough=c.REACH_ERROR, dwell=c.DWELL):
            pass
        elif op.phase == "close" and op.elapsed(t) > 0.5 + op.style.pause:
            op.set_phase("push", t)
        elif op.phase == "push":
            # Lead the door by a little: the hand pulls the handle along the arc, the door follows.
            self.theta = min(OPEN_ANGLE, max(self.theta, task.door_angle(w)) + self.PUSH_RATE * dt)
            pos, rot = handle_at(self.theta)
            op.rot = rot
            op.base[0] = KINOVA_PUSH_IN * self.theta / OPEN_ANGLE
            op.retarget(pos + off(0, 0, 0.002))
            if self.theta >= OPEN_ANGLE and task.door_angle(w) > OPEN_ANGLE - 0.08:
                op.grip = 0.3
                op.set_phase("release", t)
        elif op.phase == "release" and op.elapsed(t) > 0.5:
            # up off the handle and back toward the shoulder (the hand is near the end of its reach)
            o, _ = w.controllers["kinova"].base_frame(w.data)
            back = o[:2] - op.goal[:2]
            back *= 0.12 / float(np.linalg.norm(back))
            lift = op.goal[2] + 0.05
            op.aim(op.goal + off(back[0], back[1], 0.05), via_height=lift)  # up first: the fingers straddle the bar
            op.set_phase("raise", t)
        elif op.phase == "raise" and op.at_goal():
            o, r = w.controllers["kinova"].base_frame(w.data)
            op.rot = DOWN_Y.copy()
            op.aim(o + r @ np.array([0.2, 0.0, 0.2]))  # hand in front of the shoulder, above the base
            op.set_phase("stow", t)
        elif op.phase == "stow" and (op.at_goal(0.02) or op.elapsed(t) > 2.5):
            op.hold_local = True
            op.set_phase("aside", t)
        elif op.phase == "aside":
            # odometry y is the robot's left: -x in the world for a robot facing +y
            aside = -(KINOVA_ASIDE - KINOVA_START[0])
            op.base[0] = _ramp(op.base[0], 0.0, 0.2 * dt)
            op.base[1] = _ramp(op.base[1], aside, 0.3 * dt)
            if op.base[1] == aside and float(task.base_xy(w, "kinova")[0]) > KINOVA_ASIDE - 0.02:
                op.set_phase("clear", t)
        return op.action(t)


class _CarryScript(GraspScript):
    """One YAM: approach above its basket handle -> descend -> close -> wait for the partner's grasp ->
    lift -> lifted -> carry -> (YAM-2: adjust at the door frame; YAM-1: pause meanwhile) -> carried ->
    lower -> release -> retreat.

    YAM-2 starts carrying a reaction time after it sees the doorway clear (the door open, the Kinova
    aside); YAM-1, which faces away from the doorway, starts when it feels the basket pull at its hand and
    then keeps its base with the basket, as two people do who carry a basket between them. Every wait is
    for something the robot sees or feels (the task's cue events), never for the partner's phase."""

    ORDER = CARRY_PHASES
    REACH_ERROR = 0.03  # basket_lift's grasp
    OPEN_TO = 0.0
    DWELL = 0.6

    def __init__(self, task: ThreeRobotTransport, world: SimWorld, op: Operator, mate: str) -> None:
        self.task, self.world, self.mate = task, world, mate
        self.leads = op.robot == "yam2"  # YAM-2 sees the doorway and leads the carry
        self._basket_at_lift: tuple[float, float] | None = None  # (x, y) of the basket once lifted
        self._last_move: tuple[float, float] | None = None  # (t, progress) when YAM-1 last moved on
        super().__init__(op)
        self.progress = 0.0  # m driven toward the other room
        self.adjusting = self.adjusted = False
        self._t: float | None = None

    def _drive(self, dt: float) -> None:
        """Advance the base along the carry: YAM-2 forward (+x of its own frame), YAM-1 backward."""
        op, task, w = self.op, self.task, self.world
        if not self.leads:  # keep with the basket as it is pulled along (pause when it pauses, step sideways)
            b = task.basket(w)[0]
            x0, y0 = self._basket_at_lift or (float(b[0]), float(b[1]))
            self.progress = min(CARRY, max(self.progress, float(b[1]) - y0))
            op.base[0] = -self.progress
            op.base[1] = float(b[0]) - x0  # odometry y is YAM-1's left: +x in the world, as it faces -y
            return
        x, y = task.base_xy(w, op.robot)
        if not self.adjusted and not self.adjusting and y + CHASSIS_FRONT >= ADJUST_AT:
            self.adjusting = True  # stop short of the door frame and re-centre on the doorway
        if self.adjusting:
            # odometry y is the robot's left, -x in the world for a robot facing +y: world x 0 is y = x0
            op.base[1] = _ramp(op.base[1], task.x0, 0.06 * dt)
            if op.base[1] == task.x0 and abs(float(x)) < 0.008:
                self.adjusting, self.adjusted = False, True
        else:
            self.progress = min(CARRY, self.progress + CARRY_SPEED * dt)
        op.base[0] = self.progress

    def action(self, t: float) -> np.ndarray:
        op, task, w = self.op, self.task, self.world
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        if self.grasp(t, task.handle_pos(w, op.robot)):
            pass
        elif op.phase == "close" and op.elapsed(t) > 0.5 + op.style.pause and op.sees(task, f"{self.mate}_holds", t):
            op.style.speed = 0.12
            op.aim(op.goal + off(0, 0, LIFT))
            op.set_phase("lift", t)
        elif op.phase == "lift" and op.at_goal():
            b = task.basket(w)[0]
            self._basket_at_lift = (float(b[0]), float(b[1]))
            op.set_phase("lifted", t)
        elif op.phase == "lifted" and op.sees(task, "basket_up", t) and self._may_go(t):
            op.hold_local = True
            op.set_phase("carry", t)
        elif op.phase == "carry":
            self._drive(dt)
            if self._stopped(t) and not self.adjusting and op.elapsed(t) > 1.0:
                op.set_phase("carried", t)
        elif op.phase == "carried" and op.sees(task, "basket_arrived", t) and op.elapsed(t) > 0.5:
            op.hold_local = False
            op.aim(op.world.controllers[op.robot].ee_world(w.data)[0] + off(0, 0, -LIFT + 0.004))
            op.set_phase("lower", t)
        else:
            put_down(op, t, op.sees(task, "basket_down", t), tol=0.008, retreat_up=0.12)
        return op.action(t)

    def _stopped(self, t: float) -> bool:
        """The carry is over for this YAM: YAM-2 has driven the whole way; YAM-1 feels the basket at rest
        (it has not moved on for the felt reaction time, and most of the way is done)."""
        if self.leads:
            return self.progress >= CARRY
        if self._last_move is None or self.progress > self._last_move[1] + 0.002:
            self._last_move = (t, self.progress)
        return self.progress > CARRY - 0.1 and t - self._last_move[0] > max(0.3, self.op.style.felt)

    def _may_go(self, t: float) -> bool:
        if self.leads:  # YAM-2 sees the doorway: go once the door is open and the Kinova is out of it
            return self.op.sees(self.task, "doorway_clear", t)
        return self.op.sees(self.task, "carry_started", t, felt=True)  # YAM-1 cannot see the doorway: go when pulled
