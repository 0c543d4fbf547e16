"""A toy team dataset generator: robots at different rates lift a shared object together.

It exists so that every part of the data path (recording, alignment across rates, tuples, stats,
samplers) can be exercised and shown without a simulator or real robots. The scene is drawn with
numpy: a top-down table with a green object between the robots; each robot's ``top`` camera is
centred on its own base and its ``wrist`` camera on its own end effector, so a robot sees its teammate
only as it appears in its own views. Each robot reaches its side of the object after a random delay,
closes its gripper, waits until every teammate holds, and lifts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chorus.data.team import TeamWriter
from chorus.embodiments import Camera, Dim, EmbodimentSpec, get_embodiment

#: Robot colours in the rendered views (RGB), by position in the team.
COLORS = ((220, 40, 40), (40, 80, 230), (230, 200, 30), (200, 60, 200))
DEFAULT_TEAM = (
    ("kinova", "kinova/mobile", "You hold the left handle of the object."),
    ("yam", "yam/arm", "You hold the right handle of the object."),
)


@dataclass(frozen=True)
class _Plan:
    """One robot's scripted motion in world coordinates (metres, seconds)."""

    base: np.ndarray  # (2,) base position
    handle: np.ndarray  # (2,) grasp point on the object
    delay: float  # start delay
    reach_time: float  # time to reach the handle


def small_camera_spec(key: str, size: int = 32) -> EmbodimentSpec:
    """A registered embodiment with its cameras shrunk to ``size`` px (toy data, tests, benchmarks)."""
    spec = get_embodiment(key)
    return spec.with_cameras(*(Camera(c.name, size, size, c.slot) for c in spec.cameras))


def _render(
    center: np.ndarray,
    scale: float,
    size: int,
    obj: np.ndarray,
    obj_lift: float,
    ees: list[np.ndarray],
    grips: list[float],
    self_index: int,
) -> np.ndarray:
    """A (size, size, 3) uint8 top-down view centred on ``center`` showing ``scale`` metres across."""
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    wx = center[0] + (xs / size - 0.5) * scale
    wy = center[1] - (ys / size - 0.5) * scale
    img = np.empty((size, size, 3), np.float32)
    img[...] = (90, 90, 90)
    half = 0.12 + 0.04 * obj_lift  # the object looks larger as it rises towards the camera
    inside = (np.abs(wx - obj[0]) < half) & (np.abs(wy - obj[1]) < 0.08 + 0.03 * obj_lift)
    img[inside] = (40, 170, 60)
    for i, (ee, g) in enumerate(zip(ees, grips, strict=True)):
        r2 = (wx - ee[0]) ** 2 + (wy - ee[1]) ** 2
        radius = 0.05 if i == self_index else 0.06
        img[r2 < radius**2] = COLORS[i % len(COLORS)]
        if g > 0.5:  # a closed gripper shows as a dark core
            img[r2 < (radius * 0.45) ** 2] = (20, 20, 20)
    return img.astype(np.uint8)


def _fill(dims: tuple[Dim, ...], base_xy: np.ndarray, base_theta: float, ee: np.ndarray, grip: float) -> np.ndarray:
    """A vector in the layout ``dims`` from named quantities (orientation held fixed)."""
    out = np.zeros(len(dims), np.float32)
    for i, d in enumerate(dims):
        if d.name in ("base_x", "base_y"):
            out[i] = base_xy[0 if d.name == "base_x" else 1]
        elif d.name == "base_theta":
            out[i] = base_theta
        elif d.group == "ee_pos":
            out[i] = ee["xyz".index(d.name[-1])] if d.name[-1] in "xyz" else 0.0
        elif d.name == "ee_qw":
            out[i] = 1.0
        elif d.group == "gripper":
            out[i] = grip
    return out


def write_synthetic_team(
    root: str | Path,
    *,
    robots: tuple[tuple[str, str, str], ...] = DEFAULT_TEAM,
    episodes: int = 4,
    seconds: float = 3.0,
    image_size: int = 32,
    seed: int = 0,
    task: str = "lift the object together",
    team: str = "toy_lift",
    look_targets: bool = False,
) -> Path:
    """Write a toy team dataset to ``root`` and return it. ``robots``: (name, embodiment key, role).
    ``look_targets``: every frame also records its robot's handle relative to its base (x, y, z) as
    ``observation.environment_state``, as ``chorus sim collect`` records a grasp target."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    specs = [small_camera_spec(key, image_size) for _, key, _ in robots]
    writer = TeamWriter.create(
        root,
        team=team,
        task=task,
        robots=[(n, s, role) for (n, _, role), s in zip(robots, specs, strict=True)],
        env_state_names=["target_x", "target_y", "target_z"] if look_targets else None,
    )
    n = len(robots)
    for _ in range(episodes):
        obj = rng.uniform(-0.05, 0.05, size=2)
        plans = []
        for i in range(n):
            ang = math.pi + 2 * math.pi * i / n  # robots spread around the object
            direction = np.array([math.cos(ang), math.sin(ang)])
            plans.append(
                _Plan(
                    base=obj + 0.55 * direction,
                    handle=obj + 0.14 * direction,
                    delay=float(rng.uniform(0.0, 0.6)),
                    reach_time=float(rng.uniform(0.8, 1.2)),
                )
            )
        grasp_at = [p.delay + p.reach_time + 0.2 for p in plans]
        lift_at = max(grasp_at) + 0.3  # nobody lifts before everyone holds

        def ee_at(
            i: int, t: float, plans: list[_Plan] = plans, grasp_at: list[float] = grasp_at, lift_at: float = lift_at
        ) -> tuple[np.ndarray, float, float]:
            p = plans[i]
            s = np.clip((t - p.delay) / p.reach_time, 0.0, 1.0)
            s = 0.5 - 0.5 * math.cos(math.pi * s)
            xy = p.base + (p.handle - p.base) * s
            lift = float(np.clip((t - lift_at) / 1.0, 0.0, 1.0))
            grip = 1.0 if t >= grasp_at[i] else 0.0
            return np.array([xy[0], xy[1], 0.1 + 0.25 * lift]), grip, lift

        ep = writer.start_episode()
        starts = {name: float(rng.uniform(0.0, 0.05)) for name, _, _ in robots}  # streams start unevenly
        for i, ((name, _, _), spec) in enumerate(zip(robots, specs, strict=True)):
            dt = 1.0 / spec.control_hz
            for k in range(max(2, int(seconds * spec.control_hz))):
                t = starts[name] + k * dt
                states = [ee_at(j, t) for j in range(n)]
                ee, grip, lift = states[i]
                nxt, ngrip, _ = ee_at(i, t + dt)
                base = plans[i].base
                theta = math.atan2(*(plans[i].handle - base)[::-1])
                noise = rng.normal(0, 0.002, 3)
                state = _fill(spec.state, base, theta, ee + noise, grip)
                action = _fill(spec.action, base, theta, nxt, ngrip)
                ees = [s[0][:2] for s in states]
                grips = [s[1] for s in states]
                images = {}
                for cam in spec.cameras:
                    if cam.name == "wrist":
                        images[cam.name] = _render(ee[:2], 0.5, cam.height, obj, lift, ees, grips, i)
                    else:
                        images[cam.name] = _render(base + 0.4 * (obj - base), 1.4, cam.height, obj, lift, ees, grips, i)
                target = np.array([*(plans[i].handle - base), 0.1]) if look_targets else None
                ep[name].add_frame(state=state, action=action, images=images, env_state=target)
        writer.save_episode(ep, start_time=starts)
    writer.finalize()
    return root


# ------------------------------------------------------------------------------------ the square probe
SQUARE_SIZE = 32
SQUARE_STATE = np.array([0.3, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0], np.float32)  # ARX arm: ee xyz, rpy, gripper
SQUARE_SHIFT = 0.1  # m the target moves to the square's side


def square_image(side: int, rng: np.random.Generator) -> np.ndarray:
    """A grey (32, 32, 3) view with a red 12 px square in the left (side -1) or right (+1) half."""
    n = SQUARE_SIZE
    img = np.full((n, n, 3), 128, np.uint8)
    x = int(rng.integers(0, 4)) if side < 0 else int(rng.integers(n // 2, n - 12))
    y = int(rng.integers(0, n - 12))
    img[y : y + 12, x : x + 12] = (220, 30, 30)
    return img


def square_observation(side: int, rng: np.random.Generator) -> dict:
    """The probe robot's observation: only the top camera carries the cue (the wrist view is blank)."""
    blank = np.full((SQUARE_SIZE, SQUARE_SIZE, 3), 90, np.uint8)
    return {"state": SQUARE_STATE.copy(), "images": {"top": square_image(side, rng), "wrist": blank}}


def write_square_team(root: Path, episodes: int = 12, seed: int = 0, jitter: float = 0.0) -> Path:
    """A one-robot team whose actions depend only on the image: move 0.1 m toward the side of the top
    camera where a red square is. State, prompt and the other action dims are constant, plus Gaussian
    noise of std ``jitter`` (m / rad) on z and the rotations when asked for (sensor jitter)."""
    rng = np.random.default_rng(seed)
    spec = small_camera_spec("arx/arm", SQUARE_SIZE)
    writer = TeamWriter.create(root, team="probe", task="move to the square", robots=[("arx", spec, "you move")])
    for e in range(episodes):
        side = -1 if e % 2 == 0 else 1
        obs = square_observation(side, rng)
        ep = writer.start_episode()
        for _ in range(15):
            state = SQUARE_STATE.copy()
            action = SQUARE_STATE.copy()
            action[:2] += SQUARE_SHIFT * side
            action[6] = 1.0 if side > 0 else 0.0
            if jitter:
                state[2:6] += rng.normal(0.0, jitter, 4)
                action[2:6] += rng.normal(0.0, jitter, 4)
            ep["arx"].add_frame(state=state, action=action, images=obs["images"])
        writer.save_episode(ep, start_time={"arx": 0.0})
    writer.finalize()
    return root
