"""The simulated world: one MuJoCo model holding a task's scene and every robot, advanced in simulated time.

Each robot's latest action is held between its own control ticks; the low-level controllers (IK and
servos) run at 100 Hz on every robot; physics at 500 Hz. Renders come from each robot's own cameras.
"""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np

from chorus.embodiments import EmbodimentSpec
from chorus.errors import ChorusError
from chorus.sim.robots import (
    CAMERA_MOUNTS,
    RobotController,
    euler_to_mat,
    lookat_xyaxes,
    mat_to_euler,
    mat_to_quat,
    quat_to_mat,
    robot_mjcf,
)

PHYSICS_DT = 0.002
CONTROL_EVERY = 5  # physics steps per low-level control update (100 Hz)
MAX_RENDER = 512
OVERVIEW_POS = (1.45, -1.1, 1.55)  # the third-person camera used for videos (tasks may move it)
OVERVIEW_TARGET = (0.0, 0.0, 0.5)


@dataclass(frozen=True)
class RobotPlacement:
    """A robot of the team: its name, which simulated body, its embodiment spec, and where it starts."""

    name: str
    kind: str  # "kinova" | "arx" | "yam": geometry in chorus.sim.robots.GEOMETRY
    spec: EmbodimentSpec
    pos: tuple[float, float]
    yaw: float


#: The hand pointing straight down with its fingers closing along the mount's y axis, in the mount frame.
#: Robots that command roll-pitch-yaw express the hand's rotation relative to it: the raw angles of a
#: down-pointing hand sit exactly at the gimbal lock (pitch 90°), where measured roll and yaw are noise
#: (std 0.7-1.0 rad across frames of one steady grasp); relative to it working poses have pitch ~0 and
#: roll = the twist about the approach axis (±90° for a robot facing along ±y).
EULER_REFERENCE = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


class ActionCodec:
    """An embodiment's action/state vector <-> (base, ee position, ee rotation matrix, gripper)."""

    def __init__(self, spec: EmbodimentSpec) -> None:
        self.spec = spec
        groups = [d.group for d in spec.action]
        self.base = [i for i, g in enumerate(groups) if g == "base"]
        self.pos = [i for i, g in enumerate(groups) if g == "ee_pos"]
        self.rot = [i for i, g in enumerate(groups) if g == "ee_rot"]
        self.grip = [i for i, g in enumerate(groups) if g == "gripper"]
        if len(self.pos) != 3 or len(self.rot) not in (3, 4) or len(self.grip) != 1 or len(self.base) not in (0, 3):
            raise ChorusError(
                f"'{spec.key}' cannot drive a simulated robot: it needs 3 ee_pos, 3 or 4 ee_rot, 1 gripper "
                "and 0 or 3 base dims"
            )
        self.quat = len(self.rot) == 4

    def decode(self, a: np.ndarray, base_now: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        base = a[self.base] if self.base else base_now
        r = quat_to_mat(a[self.rot]) if self.quat else EULER_REFERENCE @ euler_to_mat(a[self.rot])
        return base, a[self.pos], r, float(a[self.grip[0]])

    def encode(self, base: np.ndarray, pos: np.ndarray, rot: np.ndarray, grip: float) -> np.ndarray:
        out = np.zeros(self.spec.action_dim, np.float64)
        if self.base:
            out[self.base] = base
        out[self.pos] = pos
        out[self.rot] = mat_to_quat(rot) if self.quat else mat_to_euler(EULER_REFERENCE.T @ rot)
        out[self.grip] = grip
        return out


def scene_xml(
    bodies: str,
    robots: list[RobotPlacement],
    *,
    extra_assets: str = "",
    overview: tuple[tuple[float, float, float], tuple[float, float, float]] = (OVERVIEW_POS, OVERVIEW_TARGET),
) -> str:
    """The whole MJCF: scene ``bodies``, every robot, and the third-person ``overview`` (camera position, target)."""
    cam_pos, cam_target = overview
    parts = [robot_mjcf(r.name, r.kind, r.pos, r.yaw) for r in robots]
    return f"""
<mujoco model="chorus_team">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="elliptic" impratio="10" noslip_iterations="2"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <global offwidth="{MAX_RENDER}" offheight="{MAX_RENDER}"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <asset>{extra_assets}</asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" castshadow="false" diffuse="0.3 0.3 0.3" directional="true"/>
    <geom name="floor" type="plane" size="3 3 1.5" rgba="0.82 0.8 0.76 1" contype="1" conaffinity="1"/>
    <camera name="overview" pos="{" ".join(map(str, cam_pos))}" xyaxes="{lookat_xyaxes(cam_pos, cam_target)}"
            fovy="50"/>
    {bodies}
    {"".join(b for b, _, _ in parts)}
  </worldbody>
  <contact>{"".join(c for _, _, c in parts)}</contact>
  <actuator>{"".join(a for _, a, _ in parts)}</actuator>
</mujoco>"""


class SimWorld:
    """MuJoCo model + data + every robot's controller and held command. Thread-safe through ``lock``."""

    def __init__(self, xml: str, robots: list[RobotPlacement]) -> None:
        try:
            self.model = mujoco.MjModel.from_xml_string(xml)
        except ValueError as e:
            raise ChorusError(f"scene does not compile: {e}") from None
        self.data = mujoco.MjData(self.model)
        for r in robots:
            unknown = [c.name for c in r.spec.cameras if c.name not in CAMERA_MOUNTS]
            if unknown:
                raise ChorusError(
                    f"robot '{r.name}' ({r.spec.key}) has cameras {unknown} the simulator does not mount; "
                    f"simulated robots carry {list(CAMERA_MOUNTS)}"
                )
        self.robots = {r.name: r for r in robots}
        self.controllers = {r.name: RobotController(self.model, r.name, r.kind) for r in robots}
        self.codecs = {r.name: ActionCodec(r.spec) for r in robots}
        self.targets: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}
        self.lock = threading.RLock()
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}  # used on the GL thread only
        self._geoms: dict[str, set[int]] = {}
        self._gl = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chorus-gl")
        self._steps = 0

    @property
    def time(self) -> float:
        return float(self.data.time)

    def settle(self) -> None:
        """Arms to their home pose, forward kinematics, then hold every robot there (targets = current pose)."""
        for c in self.controllers.values():
            c.go_home(self.data)
        mujoco.mj_forward(self.model, self.data)
        for name, c in self.controllers.items():
            pos, rot = c.ee_local(self.data)
            self.targets[name] = (c.base_pose(self.data), pos, rot, c.gripper(self.data))

    # ------------------------------------------------------------------------------------------- robots
    def set_action(self, name: str, action: np.ndarray) -> None:
        spec = self.robots[name].spec
        a = np.asarray(action, np.float64)
        if a.shape != (spec.action_dim,):
            raise ChorusError(f"robot '{name}': action has shape {a.shape}, '{spec.key}' takes ({spec.action_dim},)")
        if not np.isfinite(a).all():
            raise ChorusError(f"robot '{name}': action contains NaN or inf")
        a = spec.clip_action(a)
        with self.lock:
            self.targets[name] = self.codecs[name].decode(a, self.controllers[name].base_pose(self.data))

    def as_recorded(self, name: str, action: np.ndarray) -> np.ndarray:
        """``action`` as :meth:`current_action` would read it back once set (clipped, through the robot's
        codec), without setting it: how a command the robot was not sent is recorded."""
        a = self.robots[name].spec.clip_action(np.asarray(action, np.float64))
        with self.lock:
            base, pos, rot, grip = self.codecs[name].decode(a, self.controllers[name].base_pose(self.data))
        return self.codecs[name].encode(base, pos, rot, grip)

    def state(self, name: str) -> np.ndarray:
        """The robot's measured state in its spec's layout (base odometry, ee pose in its mount frame, gripper)."""
        c = self.controllers[name]
        with self.lock:
            pos, rot = c.ee_local(self.data)
            return self.codecs[name].encode(c.base_pose(self.data), pos, rot, c.gripper(self.data))

    def current_action(self, name: str) -> np.ndarray:
        base, pos, rot, grip = self.targets[name]
        return self.codecs[name].encode(base, pos, rot, grip)

    # ------------------------------------------------------------------------------------------- time
    def advance_to(self, t: float) -> None:
        """Step physics until sim time reaches ``t`` (held commands, 100 Hz controllers)."""
        with self.lock:
            while self.data.time < t - 1e-9:
                if self._steps % CONTROL_EVERY == 0:
                    for name, c in self.controllers.items():
                        c.command(self.data, *self.targets[name])
                mujoco.mj_step(self.model, self.data)
                self._steps += 1

    # ------------------------------------------------------------------------------------------- render
    # OpenGL contexts belong to the thread that made them current, so every render runs on one
    # dedicated thread; callers (any thread) hold the world lock meanwhile, so physics cannot move.
    def renderer(self, h: int, w: int) -> mujoco.Renderer:
        if h > MAX_RENDER or w > MAX_RENDER or h < 8 or w < 8:
            raise ChorusError(f"camera resolution {h}x{w} is outside what the renderer makes (8..{MAX_RENDER} px)")
        key = (h, w)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, h, w)
        return self._renderers[key]

    def _render_on_gl_thread(
        self, camera: str, h: int, w: int, segmentation: bool, data: mujoco.MjData | None = None
    ) -> np.ndarray:
        r = self.renderer(h, w)
        if segmentation:
            r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data if data is None else data, camera=camera)
            return r.render().copy()
        finally:
            if segmentation:
                r.disable_segmentation_rendering()

    def render(
        self, camera: str, h: int, w: int, *, segmentation: bool = False, data: mujoco.MjData | None = None
    ) -> np.ndarray:
        """One camera's view (``segmentation``: (H, W, 2) object ids and types). ``data``: render another
        state of this model (a copy with some bodies moved) instead of the live one."""
        with self.lock:
            return self._gl.submit(self._render_on_gl_thread, camera, h, w, segmentation, data).result()

    def close(self) -> None:
        def free() -> None:
            for r in self._renderers.values():
                r.close()
            self._renderers.clear()

        self._gl.submit(free).result()
        self._gl.shutdown()

    # ------------------------------------------------------------------------------------------- queries
    def body_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise KeyError(name)
        return i

    def geom_id(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def in_contact(self, geom_a: int, geoms_b: set[int]) -> bool:
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            if (c.geom1 == geom_a and c.geom2 in geoms_b) or (c.geom2 == geom_a and c.geom1 in geoms_b):
                return True
        return False

    def robot_geoms(self, robot: str) -> set[int]:
        """Every geom of a robot's body tree (chassis, mast, arm, fingers)."""
        if robot not in self._geoms:
            m, root = self.model, self.body_id(f"{robot}/base")
            out = set()
            for g in range(m.ngeom):
                b = m.geom_bodyid[g]
                while b not in (0, root):
                    b = m.body_parentid[b]
                if b == root:
                    out.add(g)
            self._geoms[robot] = out
        return self._geoms[robot]

    def collisions(self, *, static: tuple[str, ...] = (), margin: float = 0.0) -> list[tuple[str, str]]:
        """Which robots overlap each other, or one of the named ``static`` geoms (a door frame, a wall),
        right now: pairs (robot, other). Geometric (signed distances of every geom pair, arms included,
        which do not collide physically), so scoring sees a brush that physics would not."""
        statics = {n: self.geom_id(n) for n in static}
        missing = [n for n, g in statics.items() if g < 0]
        if missing:
            raise ChorusError(f"no geoms named {missing} in this scene")
        names = list(self.robots)
        hits: list[tuple[str, str]] = []
        with self.lock:
            for i, a in enumerate(names):
                others = [(b, self.robot_geoms(b)) for b in names[i + 1 :]] + [(n, {g}) for n, g in statics.items()]
                for b, geoms_b in others:
                    if any(
                        mujoco.mj_geomDistance(self.model, self.data, ga, gb, margin + 0.05, None) < margin
                        for ga in self.robot_geoms(a)
                        for gb in geoms_b
                    ):
                        hits.append((a, b))
        return hits

    def held(self, robot: str) -> list[str]:
        """The geoms both of the robot's fingers touch right now, its own excluded (names, sorted; an
        unnamed geom as ``geom<id>``): what its gripper has hold of, whatever the task meant it to hold."""
        fingers = self.geom_id(f"{robot}/finger_l"), self.geom_id(f"{robot}/finger_r")
        d = self.data
        pairs = [(int(d.contact[i].geom1), int(d.contact[i].geom2)) for i in range(d.ncon)]
        both = touched_by_both(pairs, fingers, self.robot_geoms(robot))
        return sorted(mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}" for g in both)

    def grasping(self, robot: str, geoms: set[int]) -> bool:
        """Both of the robot's fingers touch one of ``geoms``, and the gripper is commanded closed."""
        left, right = self.geom_id(f"{robot}/finger_l"), self.geom_id(f"{robot}/finger_r")
        closed = self.targets[robot][3] > 0.5
        return closed and self.in_contact(left, geoms) and self.in_contact(right, geoms)


def touched_by_both(contacts: list[tuple[int, int]], fingers: tuple[int, int], own: set[int]) -> set[int]:
    """The geoms that each of ``fingers`` is in contact with (``contacts``: geom id pairs), ``own`` excluded.

    >>> sorted(touched_by_both([(1, 7), (7, 2), (1, 9), (2, 4), (1, 4)], (1, 2), own={4}))
    [7]
    >>> touched_by_both([(7, 1), (2, 7), (1, 3)], (1, 2), own=set())
    {7}
    """
    touched: tuple[set[int], set[int]] = (set(), set())
    for a, b in contacts:
        for k, f in enumerate(fingers):
            if a == f:
                touched[k].add(b)
            elif b == f:
                touched[k].add(a)
    return (touched[0] & touched[1]) - own


def yaw_facing(frm: tuple[float, float], to: tuple[float, float]) -> float:
    return math.atan2(to[1] - frm[1], to[0] - frm[0])
