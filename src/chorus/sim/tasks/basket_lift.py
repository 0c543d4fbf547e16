"""basket_lift (paper App. B): an ARX-like and a Kinova-like robot, both at 10 Hz, face each other across
a table; each grasps one handle of a basket, they lift it together and put it down fully on a mat.
Lifting before the teammate holds its handle tilts the basket off the other side.

Score: 1 = both robots grasped their handle and the basket ends resting fully on the mat; 0.5 = only
one robot secured its end (or both did and the basket missed the mat); 0 otherwise.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from chorus.sim.cue import Cue
from chorus.sim.tasks.base import TABLE_Z, Task, basket_xml, register_task, table_xml
from chorus.sim.teleop import CARRY_PHASES, GraspScript, Operator, off, put_down, random_style
from chorus.sim.world import RobotPlacement, SimWorld

BASKET_HALF = (0.12, 0.09, 0.045)  # bottom half extents x, y; wall half height
#: Handle bar centre beyond the wall and half length, m: room for a gripper opened wide around the bar
#: (it grips like a laundry basket's handle; see _BasketScript).
HANDLE_OUT = 0.085
HANDLE_HALF_LENGTH = 0.08
HANDLE_Z = 0.08  # handle bar centre above the basket bottom, m
MAT_HALF = (0.17, 0.14)
MAT_DX = 0.22  # the mat sits this far along +x from the basket's start


@register_task
class BasketLift(Task):
    name = "basket_lift"
    task_text = "lift the basket together and place it on the mat"
    horizon_s = 22.0
    #: The whole 50-action chunk at 10 Hz (the paper's App. B executes 30): here a chunk planned mid-descent
    #: closes early (docs/demo.md).
    execution_s = 5.0
    #: The demonstrator's revision: what each one changed, and why, is docs/sim.md's "Demonstrator revisions".
    revision = 5

    def robots(self) -> list[RobotPlacement]:
        return [
            self.placement("arx", "arx/mobile", 10.0, (0.0, -0.48), math.pi / 2),
            self.placement("kinova", "kinova/mobile", 10.0, (0.0, 0.48), -math.pi / 2),
        ]

    def roles(self) -> dict[str, str]:
        return {"arx": "you hold the near handle", "kinova": "you hold the far handle"}

    def scene(self, rng: np.random.Generator) -> str:
        bx = float(rng.uniform(-0.17, -0.05))  # the basket anywhere in a 12 x 8 cm region
        by = float(rng.uniform(-0.04, 0.04))
        self.start = (bx, by)
        self.mat = (bx + MAT_DX, 0.0)
        clutter = ""
        if self.config.distractors:  # clothing-like pieces lying in the basket
            for i, (dx, dy, rgba) in enumerate(((-0.05, 0.02, "0.8 0.2 0.6 1"), (0.05, -0.03, "0.2 0.6 0.8 1"))):
                clutter += f"""
<body name="cloth{i}" pos="{bx + dx} {by + dy} {TABLE_Z + 0.03}"><freejoint/>
  <geom type="box" size="0.045 0.035 0.008" rgba="{rgba}" mass="0.02" euler="0 0 {0.5 * i}"/></body>"""
        basket = basket_xml(
            (bx, by, TABLE_Z + 0.01),
            BASKET_HALF,
            handle_out=HANDLE_OUT,
            handle_z=HANDLE_Z,
            handle_half_length=HANDLE_HALF_LENGTH,
        )
        return f"""
{table_xml()}
<geom name="mat" type="box" size="{MAT_HALF[0]} {MAT_HALF[1]} 0.002" pos="{self.mat[0]} {self.mat[1]} {TABLE_Z + 0.002}"
      rgba="0.2 0.35 0.75 1" contype="1" conaffinity="1"/>
{basket}
{clutter}"""

    # ------------------------------------------------------------------------------------------- state
    def handle_geom(self, world: SimWorld, robot: str) -> int:
        return world.geom_id("handle_neg" if robot == "arx" else "handle_pos")

    grasp_events: ClassVar[dict[str, str]] = {"arx": "arx_grasped", "kinova": "kinova_grasped"}

    def grasp_target(self, world: SimWorld, robot: str) -> np.ndarray:
        return self.handle_pos(world, robot)

    cues: ClassVar[tuple[Cue, ...]] = (
        Cue("arx", "kinova_holds", ("kinova", "basket"), "the Kinova has hold of its handle: lift together"),
        Cue("kinova", "arx_holds", ("arx", "basket"), "the ARX has hold of its handle: lift together"),
        # While both hold the basket, what the teammate's end does shows in its arm (the basket's own
        # motion is partly the waiting robot's doing, so it is not counted)
        Cue("arx", "basket_up", ("kinova",), "the basket is up at both ends: carry it over"),
        Cue("kinova", "basket_up", ("arx",), "the basket is up at both ends: carry it over"),
        Cue("arx", "basket_over_mat", ("kinova",), "the basket is over the mat: lower it"),
        Cue("kinova", "basket_over_mat", ("arx",), "the basket is over the mat: lower it"),
        Cue("arx", "basket_down", ("kinova",), "the basket rests on the mat: let go", after="basket_over_mat"),
        Cue("kinova", "basket_down", ("arx",), "the basket rests on the mat: let go", after="basket_over_mat"),
    )

    def cue_event(self, world: SimWorld, event: str) -> bool:
        if event in ("kinova_holds", "arx_holds"):
            r = event.removesuffix("_holds")
            return world.grasping(r, {self.handle_geom(world, r)})
        if event in ("basket_up", "basket_over_mat", "basket_down"):
            pos, rot = self.basket(world)
            height = float(pos[2]) - (TABLE_Z + 0.01)
            if event == "basket_up":
                return height > _BasketScript.LIFT - 0.02 and rot[2, 2] > 0.995
            if event == "basket_over_mat":
                over = float(np.hypot(pos[0] - self.mat[0], pos[1] - self.mat[1])) < 0.02
                return over and height > 0.05
            return height < 0.006 and rot[2, 2] > 0.995
        return super().cue_event(world, event)

    def handle_pos(self, world: SimWorld, robot: str) -> np.ndarray:
        return world.data.geom_xpos[self.handle_geom(world, robot)].copy()

    def basket(self, world: SimWorld) -> tuple[np.ndarray, np.ndarray]:
        b = world.body_id("basket")
        return world.data.xpos[b].copy(), world.data.xmat[b].reshape(3, 3).copy()

    def workspace_geoms(self, world: SimWorld) -> set[int]:
        return {
            world.geom_id(n)
            for n in ("basket_bottom", "basket_wall_n", "basket_wall_s", "handle_neg", "handle_pos", "mat")
        }

    def on_mat(self, world: SimWorld) -> bool:
        """Resting (bottom at table height, level) with its whole footprint on the mat."""
        pos, rot = self.basket(world)
        hx, hy, _ = BASKET_HALF
        level = rot[2, 2] > 0.97
        inside = abs(pos[0] - self.mat[0]) <= MAT_HALF[0] - hx + 0.005 and abs(pos[1] - self.mat[1]) <= (
            MAT_HALF[1] - hy + 0.005
        )
        return bool(level and inside and pos[2] < TABLE_Z + 0.03)

    def track(self, world: SimWorld) -> None:
        o = self.outcome
        for r in ("arx", "kinova"):
            held = world.grasping(r, {self.handle_geom(world, r)})
            o[f"{r}_grasped"] = o.get(f"{r}_grasped", False) or held
        o["on_mat"] = self.on_mat(world)

    def score(self) -> float:
        o = self.outcome
        both = o.get("arx_grasped", False) and o.get("kinova_grasped", False)
        if both and o.get("on_mat", False):
            return 1.0
        if o.get("arx_grasped", False) or o.get("kinova_grasped", False):
            return 0.5
        return 0.0

    # ------------------------------------------------------------------------------------------- operators
    def operators(self, world: SimWorld, rng: np.random.Generator) -> dict[str, object]:
        late = str(rng.choice(["arx", "kinova"]))  # who moves first varies
        delays = {r: float(rng.uniform(0, 1.5)) if r == late else 0.0 for r in ("arx", "kinova")}
        ops = {r: Operator(world, r, random_style(rng, extra_delay=d, reacts=True), rng) for r, d in delays.items()}
        scripts = {r: _BasketScript(self, world, ops[r], mate) for r, mate in (("arx", "kinova"), ("kinova", "arx"))}
        return scripts


class _BasketScript(GraspScript):
    """approach roughly above the handle -> align -> descend -> close -> wait for the teammate's grasp -> lift
    -> carry over the mat -> lower -> release -> retreat. While both hold the basket, each waits at the end
    of every joint move until it sees the basket there (up at both ends, over the mat, resting on it), and
    acts a reaction time after it does; both move at one carrying speed, as two people carrying a basket
    do."""

    LIFT = 0.12
    #: A first reach off by up to 3 cm, then align above the handle, with the gripper wide open: with exact
    #: reaches a policy never saw a correction, and its own reach, 1-3 cm off (the 64 px head camera
    #: cannot place the basket finer), landed half-open fingers on the bar (docs/demo.md).
    REACH_ERROR = 0.03
    OPEN_TO = 0.0
    #: Rest at the bottom before closing, s: a policy placed its close 3-4 ticks (0.3-0.4 s) before the
    #: demonstrations' and closed 2.5-4.5 cm above the bar (docs/demo.md).
    DWELL = 0.6
    CARRY_SPEED = 0.12
    ORDER = CARRY_PHASES

    def __init__(self, task: BasketLift, world: SimWorld, op: Operator, mate: str) -> None:
        self.task, self.world, self.mate = task, world, mate
        super().__init__(op)

    def action(self, t: float) -> np.ndarray:
        op, task, w = self.op, self.task, self.world
        if self.grasp(t, task.handle_pos(w, op.robot)):
            pass
        elif op.phase == "close" and op.elapsed(t) > 0.5 + op.style.pause and op.sees(task, f"{self.mate}_holds", t):
            op.style.speed = self.CARRY_SPEED
            self.lift_from = op.goal.copy()
            op.aim(self.lift_from + off(0, 0, self.LIFT))
            op.set_phase("lift", t)
        elif op.phase == "lift" and op.at_goal():
            op.set_phase("lifted", t)
        elif op.phase == "lifted" and op.sees(task, "basket_up", t):
            op.aim(self.lift_from + off(task.mat[0] - task.start[0], task.mat[1] - task.start[1], self.LIFT))
            op.set_phase("carry", t)
        elif op.phase == "carry" and op.at_goal():
            op.set_phase("carried", t)
        elif op.phase == "carried" and op.sees(task, "basket_over_mat", t):
            op.aim(op.goal + off(0, 0, -self.LIFT + 0.004))
            op.set_phase("lower", t)
        else:
            put_down(op, t, op.sees(task, "basket_down", t), tol=0.006, retreat_up=0.1)
        return op.action(t)
