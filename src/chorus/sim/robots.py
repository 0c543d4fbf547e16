"""Simulated mobile manipulators: MJCF for a holonomic base, a 6-joint arm, a parallel gripper and two
egocentric cameras, plus the controller that turns a robot's absolute targets into joint commands.

Every robot has the same structure (TidyBot++-like) with its own geometry: link lengths, mount height,
gripper aperture, finger size, colours. The controller only reads the robot's own joints and its own
end-effector site: base targets go to the base servos, the end-effector pose target (in the robot's
base frame) goes through damped least-squares differential IK on the arm joints, and the gripper
fraction (0 open, 1 closed) sets the finger servos, whose force is limited so a grasp holds by friction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

ARM_JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")
#: Camera mounts every simulated robot has; an embodiment spec picks which of them it uses.
CAMERA_MOUNTS = ("top", "wrist", "rear")
#: A bent, non-singular start pose: upper arm raised, elbow and wrist down (the gripper points down).
HOME = np.array([0.0, -1.4, 2.5, 0.0, 0.47, 0.0])
BASE_JOINTS = ("base_x", "base_y", "base_yaw")


@dataclass(frozen=True)
class RobotGeometry:
    """The physical differences between the simulated embodiments."""

    mount_height: float  # shoulder above the floor, m
    upper_arm: float  # shoulder -> elbow, m
    forearm: float  # elbow -> wrist, m
    finger_open: float  # per-finger travel from closed, m (aperture = 2x)
    finger_force: float  # grip force limit per finger, N
    finger_length: float
    body_rgba: str
    arm_rgba: str
    finger_rgba: str
    head_height: float  # head camera above the floor, m
    head_pitch: float  # head camera looks down by this angle, rad
    #: A head camera off the arm's line, as (position, look-at point, fovy) in the base frame; None = on the
    #: mast behind the shoulder, pitched down by ``head_pitch``, where the arm at rest hides what lies ahead.
    head_view: tuple[tuple[float, float, float], tuple[float, float, float], float] | None = None


GEOMETRY: dict[str, RobotGeometry] = {
    "kinova": RobotGeometry(
        0.62,
        0.36,
        0.34,
        0.045,
        40.0,
        0.05,
        "0.25 0.25 0.3 1",
        "0.55 0.6 0.7 1",
        "0.9 0.5 0.1 1",
        1.4,
        0.95,
        # beside the arm, looking across the desk at the teammate's hands (`chorus sim cues`)
        head_view=((0.0, 0.28, 1.2), (0.6, -0.05, 0.55), 55.0),
    ),
    "arx": RobotGeometry(
        0.58,
        0.32,
        0.30,
        0.040,
        35.0,
        0.045,
        "0.3 0.2 0.2 1",
        "0.75 0.3 0.3 1",
        "0.2 0.8 0.3 1",
        1.35,
        0.95,
        head_view=((0.0, 0.28, 1.25), (0.7, -0.05, 0.55), 50.0),  # likewise, a little higher
    ),
    "yam": RobotGeometry(
        0.62,
        0.30,
        0.28,
        0.035,
        30.0,
        0.04,
        "0.2 0.3 0.2 1",
        "0.3 0.7 0.4 1",
        "0.9 0.8 0.1 1",
        1.3,
        0.95,
        # beside the arm, looking across the desk at the teammate (the mast camera saw the arm's back)
        head_view=((0.05, 0.25, 1.2), (0.5, -0.03, 0.5), 55.0),
    ),
}


def lookat_xyaxes(pos: tuple[float, float, float], target: tuple[float, float, float]) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` with the world's z up."""
    d = np.subtract(target, pos, dtype=float)
    d /= np.linalg.norm(d)
    x = np.cross(d, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, d)
    return " ".join(f"{v:.4f}" for v in (*x, *y))


def _head_camera(p: str, g: RobotGeometry) -> str:
    if g.head_view is None:
        axes = f"0 -1 0 {math.sin(g.head_pitch)} 0 {math.cos(g.head_pitch)}"
        return f'<camera name="{p}/top" pos="-0.2 0 {g.head_height}" fovy="75" xyaxes="{axes}"/>'
    pos, target, fovy = g.head_view
    return (
        f'<camera name="{p}/top" pos="{pos[0]} {pos[1]} {pos[2]}" fovy="{fovy}" xyaxes="{lookat_xyaxes(pos, target)}"/>'
    )


def robot_mjcf(prefix: str, kind: str, pos: tuple[float, float], yaw: float) -> tuple[str, str, str]:
    """-> (body XML for <worldbody>, actuator XML, contact XML). Every name starts with ``prefix/``."""
    g = GEOMETRY[kind]
    p = prefix
    qw, qz = math.cos(yaw / 2), math.sin(yaw / 2)
    fl = g.finger_length
    mast_x, mast_y, mast_z = (-0.2, 0.0, g.head_height) if g.head_view is None else g.head_view[0]
    body = f"""
<body name="{p}/base" pos="{pos[0]} {pos[1]} 0" quat="{qw} 0 0 {qz}">
  <joint name="{p}/base_x" type="slide" axis="1 0 0" damping="200" armature="5"/>
  <joint name="{p}/base_y" type="slide" axis="0 1 0" damping="200" armature="5"/>
  <joint name="{p}/base_yaw" type="hinge" axis="0 0 1" damping="100" armature="2"/>
  <geom name="{p}/chassis" type="box" size="0.22 0.2 0.09" pos="0 0 0.1" rgba="{g.body_rgba}" mass="40"
        contype="2" conaffinity="2"/>
  <geom name="{p}/mast" type="box" size="0.03 0.03 {mast_z / 2}" pos="{mast_x} {mast_y} {mast_z / 2}"
        rgba="{g.body_rgba}" mass="2" contype="0" conaffinity="0"/>
  {_head_camera(p, g)}
  <camera name="{p}/rear" pos="-0.24 0 {g.head_height - 0.1}" fovy="75"
          xyaxes="0 1 0 {-math.sin(g.head_pitch)} 0 {math.cos(g.head_pitch)}"/>
  <geom name="{p}/pedestal" type="cylinder" size="0.05 {(g.mount_height - 0.19) / 2}"
        pos="0 0 {0.19 + (g.mount_height - 0.19) / 2}" rgba="{g.body_rgba}" mass="2" contype="0" conaffinity="0"/>
  <body name="{p}/link1" pos="0 0 {g.mount_height}" gravcomp="1">
    <joint name="{p}/j1" type="hinge" axis="0 0 1" range="-2.6 2.6" damping="3" armature="0.05"/>
    <geom type="cylinder" size="0.045 0.03" rgba="{g.arm_rgba}" mass="1" contype="0" conaffinity="0"/>
    <body name="{p}/link2" gravcomp="1">
      <joint name="{p}/j2" type="hinge" axis="0 1 0" range="-2.0 2.0" damping="3" armature="0.05"/>
      <geom type="capsule" fromto="0 0 0 {g.upper_arm} 0 0" size="0.026" rgba="{g.arm_rgba}" mass="1.2"
            contype="0" conaffinity="0"/>
      <body name="{p}/link3" pos="{g.upper_arm} 0 0" gravcomp="1">
        <joint name="{p}/j3" type="hinge" axis="0 1 0" range="0.15 2.6" damping="2" armature="0.04"/>
        <geom type="capsule" fromto="0 0 0 {g.forearm} 0 0" size="0.022" rgba="{g.arm_rgba}" mass="0.8"
              contype="0" conaffinity="0"/>
        <body name="{p}/link4" pos="{g.forearm} 0 0" gravcomp="1">
          <joint name="{p}/j4" type="hinge" axis="1 0 0" range="-3.1 3.1" damping="1" armature="0.02"/>
          <geom type="sphere" size="0.032" rgba="{g.arm_rgba}" mass="0.2" contype="0" conaffinity="0"/>
          <body name="{p}/link5" gravcomp="1">
            <joint name="{p}/j5" type="hinge" axis="0 1 0" range="-2.2 2.2" damping="1" armature="0.02"/>
            <geom type="capsule" fromto="0 0 0 0.05 0 0" size="0.028" rgba="{g.arm_rgba}" mass="0.3"
                  contype="0" conaffinity="0"/>
            <body name="{p}/hand" pos="0.05 0 0" gravcomp="1">
              <joint name="{p}/j6" type="hinge" axis="1 0 0" range="-3.1 3.1" damping="1" armature="0.02"/>
              <geom name="{p}/palm" type="box" size="0.015 0.05 0.022" pos="0.015 0 0" rgba="{g.arm_rgba}"
                    mass="0.3" contype="0" conaffinity="0"/>
              <camera name="{p}/wrist" pos="0.0 0 0.05" xyaxes="0 -1 0 0.33 0 0.94" fovy="85"/>
              <site name="{p}/ee" pos="{0.03 + fl * 0.6} 0 0" size="0.005" rgba="1 0 0 0"/>
              <body name="{p}/finger_l" pos="0.03 0 0" gravcomp="1">
                <joint name="{p}/finger_l" type="slide" axis="0 1 0" range="0 {g.finger_open}" damping="5"
                       armature="0.01"/>
                <geom name="{p}/finger_l" type="box" size="{fl / 2} 0.007 0.014" pos="{fl / 2} 0.007 0"
                      rgba="{g.finger_rgba}" mass="0.05" friction="1.6 0.08 0.002" condim="4" contype="1"
                      conaffinity="1" solref="0.004 1"/>
              </body>
              <body name="{p}/finger_r" pos="0.03 0 0" gravcomp="1">
                <joint name="{p}/finger_r" type="slide" axis="0 -1 0" range="0 {g.finger_open}" damping="5"
                       armature="0.01"/>
                <geom name="{p}/finger_r" type="box" size="{fl / 2} 0.007 0.014" pos="{fl / 2} -0.007 0"
                      rgba="{g.finger_rgba}" mass="0.05" friction="1.6 0.08 0.002" condim="4" contype="1"
                      conaffinity="1" solref="0.004 1"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""
    f = g.finger_force
    act = f"""
<position name="{p}/base_x" joint="{p}/base_x" kp="3000" forcerange="-600 600"/>
<position name="{p}/base_y" joint="{p}/base_y" kp="3000" forcerange="-600 600"/>
<position name="{p}/base_yaw" joint="{p}/base_yaw" kp="1500" forcerange="-300 300"/>
<position name="{p}/j1" joint="{p}/j1" kp="400" kv="20" forcerange="-150 150"/>
<position name="{p}/j2" joint="{p}/j2" kp="600" kv="30" forcerange="-200 200"/>
<position name="{p}/j3" joint="{p}/j3" kp="400" kv="20" forcerange="-150 150"/>
<position name="{p}/j4" joint="{p}/j4" kp="80" kv="4" forcerange="-40 40"/>
<position name="{p}/j5" joint="{p}/j5" kp="80" kv="4" forcerange="-40 40"/>
<position name="{p}/j6" joint="{p}/j6" kp="60" kv="3" forcerange="-30 30"/>
<position name="{p}/finger_l" joint="{p}/finger_l" kp="2500" kv="20" forcerange="-{f} {f}"/>
<position name="{p}/finger_r" joint="{p}/finger_r" kp="2500" kv="20" forcerange="-{f} {f}"/>"""
    contact = f'<exclude body1="{p}/finger_l" body2="{p}/finger_r"/>'
    return body, act, contact


def quat_to_mat(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = q_xyzw / max(np.linalg.norm(q_xyzw), 1e-9)
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.array([w, x, y, z]))
    return m.reshape(3, 3)


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """-> (x, y, z, w), w >= 0."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(m).reshape(9))
    w, x, y, z = q
    out = np.array([x, y, z, w])
    return out if w >= 0 else -out


def euler_to_mat(rpy: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (extrinsic x, y, z) -> rotation matrix."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def mat_to_euler(m: np.ndarray) -> np.ndarray:
    sp = -float(np.clip(m[2, 0], -1.0, 1.0))
    p = math.asin(sp)
    if abs(sp) < 0.9999:
        r = math.atan2(m[2, 1], m[2, 2])
        y = math.atan2(m[1, 0], m[0, 0])
    else:  # gimbal lock: put everything in yaw
        r = 0.0
        y = math.atan2(-m[0, 1], m[1, 1])
    return np.array([r, p, y])


class RobotController:
    """Maps one robot's absolute targets to its servo commands, reading only that robot's own state."""

    def __init__(self, model: mujoco.MjModel, prefix: str, kind: str) -> None:
        self.model, self.prefix, self.kind = model, prefix, kind
        self.geometry = GEOMETRY[kind]

        def jid(n: str) -> int:
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{prefix}/{n}")

        def aid(n: str) -> int:
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{prefix}/{n}")

        self.base_qpos = np.array([model.jnt_qposadr[jid(n)] for n in BASE_JOINTS])
        self.arm_qpos = np.array([model.jnt_qposadr[jid(n)] for n in ARM_JOINTS])
        self.arm_dof = np.array([model.jnt_dofadr[jid(n)] for n in ARM_JOINTS])
        self.arm_range = np.array([model.jnt_range[jid(n)] for n in ARM_JOINTS])
        self.finger_qpos = np.array([model.jnt_qposadr[jid(n)] for n in ("finger_l", "finger_r")])
        self.base_act = np.array([aid(n) for n in BASE_JOINTS])
        self.arm_act = np.array([aid(n) for n in ARM_JOINTS])
        self.finger_act = np.array([aid(n) for n in ("finger_l", "finger_r")])
        self.ee_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{prefix}/ee")
        self.wrist_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{prefix}/link5")
        self.forearm_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{prefix}/link3")
        self.max_step = np.array([0.05, 0.05, 0.05, 0.1, 0.1, 0.1])  # rad per 10 ms control update
        # wrist centre -> end-effector site, along the hand's x axis (the approach direction)
        self.tool_offset = 0.05 + 0.03 + 0.6 * self.geometry.finger_length
        self.base_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{prefix}/base")
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def go_home(self, data: mujoco.MjData) -> None:
        data.qpos[self.arm_qpos] = HOME
        data.ctrl[self.arm_act] = HOME
        data.qpos[self.finger_qpos] = self.geometry.finger_open
        data.ctrl[self.finger_act] = self.geometry.finger_open

    # ------------------------------------------------------------------------------------------- state
    def base_pose(self, data: mujoco.MjData) -> np.ndarray:
        """Odometry (x, y, yaw) relative to the robot's start pose."""
        return data.qpos[self.base_qpos].copy()

    def base_frame(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation of the arm mount (the shoulder on the base, not turning with j1): the
        frame end-effector targets and states are expressed in."""
        r = data.xmat[self.base_body].reshape(3, 3)
        return data.xpos[self.base_body] + r[:, 2] * self.geometry.mount_height, r.copy()

    def ee_world(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.site_xpos[self.ee_site].copy(), data.site_xmat[self.ee_site].reshape(3, 3).copy()

    def ee_local(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position and rotation in the arm mount's frame."""
        o, r = self.base_frame(data)
        p, m = self.ee_world(data)
        return r.T @ (p - o), r.T @ m

    def gripper(self, data: mujoco.MjData) -> float:
        """0 open .. 1 closed, measured."""
        return float(1.0 - data.qpos[self.finger_qpos].mean() / self.geometry.finger_open)

    @staticmethod
    def _wrist_angles(rel: np.ndarray, current: np.ndarray) -> np.ndarray:
        """x-y-x Euler angles of ``rel`` (two solutions; the one nearest the current joints)."""
        b = math.acos(float(np.clip(rel[0, 0], -1.0, 1.0)))
        if abs(math.sin(b)) < 1e-4:  # degenerate: only a + c matters; keep a
            a = current[0]
            c = math.atan2(-rel[1, 2], rel[1, 1]) - a if rel[0, 0] > 0 else current[2]
            return np.array([a, b if rel[0, 0] > 0 else -b, c])
        c = math.atan2(rel[0, 1], rel[0, 2])
        a = math.atan2(rel[1, 0], -rel[2, 0])
        sols = [np.array([a, b, c]), np.array([a + math.pi, -b, c + math.pi])]
        best, best_d = sols[0], math.inf
        for raw in sols:
            sol = current + (raw - current + math.pi) % (2 * math.pi) - math.pi  # nearest equivalent angles
            d = float(np.abs(sol - current).sum())
            if d < best_d:
                best, best_d = sol, d
        return best

    # ------------------------------------------------------------------------------------------- command
    def command(
        self, data: mujoco.MjData, base: np.ndarray, ee_pos: np.ndarray, ee_rot: np.ndarray, gripper: float
    ) -> None:
        """Write servo targets: base (x, y, yaw), end-effector pose in the mount frame, gripper fraction."""
        data.ctrl[self.base_act] = base
        o, r = self.base_frame(data)
        target_p = o + r @ ee_pos
        target_r = r @ ee_rot
        # The wrist is spherical (j4, j5, j6 axes meet at the wrist centre), so position and orientation
        # decouple: damped least squares on j1-j3 places the wrist centre; j4-j6 then follow in closed
        # form, as the x-y-x Euler angles of the hand relative to the forearm.
        wrist_target = target_p - target_r[:, 0] * self.tool_offset
        err_p = np.clip(wrist_target - data.xpos[self.wrist_body], -0.04, 0.04)
        mujoco.mj_jacBody(self.model, data, self._jacp, None, self.wrist_body)
        jp = self._jacp[:, self.arm_dof[:3]]  # (3, 3)
        dq = jp.T @ np.linalg.solve(jp @ jp.T + 0.02**2 * np.eye(3), err_p)
        q = data.qpos[self.arm_qpos]
        q_new = q.copy()
        q_new[:3] = q[:3] + dq
        rel = data.xmat[self.forearm_body].reshape(3, 3).T @ target_r  # = Rx(j4) Ry(j5) Rx(j6)
        q_new[3:] = self._wrist_angles(rel, q[3:])
        step = np.clip(q_new - q, -self.max_step, self.max_step)
        data.ctrl[self.arm_act] = np.clip(q + step, self.arm_range[:, 0], self.arm_range[:, 1])
        opening = (1.0 - float(np.clip(gripper, 0.0, 1.0))) * self.geometry.finger_open
        data.ctrl[self.finger_act] = opening
