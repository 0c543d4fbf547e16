"""What a waiting robot's cameras show of the event it waits for, at the policy's resolution.

A task declares its cues (``Task.cues``): a robot that waits, the event it waits for (a predicate on the
world, ``Task.cue_event``) and the bodies that show it (teammates and shared objects). The audit runs
scripted episodes and finds the first tick each event holds. There it renders the waiting robot's
cameras twice: as they are, and with the cue's bodies put back where they were ``lead_s`` (1 s) earlier
while the waiting robot itself stays where it is now — so its own motion, which changes its views
whatever the teammate does, is not counted. Per camera: how many pixels differ (a pixel counts when it
shows a cue body in either render and its body or colour differs) and how many of the policy's patches
that touches (a patch counts when ``patch_fraction`` of its pixels differ). A policy that reads images
through ``patch``-sized patches cannot react to a cue that changes fewer than a couple of them: the
pass line is ``MIN_PATCHES`` in at least one camera.
"""

from __future__ import annotations

import copy
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from chorus.errors import ChorusError
from chorus.sim.cue import Cue, CueWatch

MIN_PATCHES = 2  # a cue must change at least this many patches in one of the waiting robot's cameras
COLOUR_STEP = 12  # a colour change above this (of 255, any channel) counts
SAMPLE_EVERY_S = 0.05  # the cue bodies' poses are kept at this interval for the "before" render


@dataclass
class CameraChange:
    camera: str
    pixels: int  # pixels of the cue's bodies that changed
    patches: int  # patches with at least patch_fraction of their pixels changed
    cue_pixels: int  # pixels showing a cue body at the event
    before: np.ndarray = field(repr=False)  # (H, W, 3) uint8: now, the cue's bodies as lead_s before
    at: np.ndarray = field(repr=False)  # (H, W, 3) uint8: now
    changed: np.ndarray = field(repr=False)  # (H, W) bool
    patch_mask: np.ndarray = field(repr=False)  # (H / patch, W / patch) bool


@dataclass
class CueResult:
    cue: Cue
    seed: int
    t: float | None  # when the event first held; None: never in this episode
    cameras: list[CameraChange]

    @property
    def best_patches(self) -> int:
        return max((c.patches for c in self.cameras), default=0)

    @property
    def passed(self) -> bool:
        return self.t is not None and self.best_patches >= MIN_PATCHES


def changed_pixels(
    seg_before: np.ndarray, seg_at: np.ndarray, rgb_before: np.ndarray, rgb_at: np.ndarray, geoms: set[int]
) -> np.ndarray:
    """(H, W) bool: pixels that show one of ``geoms`` in either frame and whose geom or colour changed.
    ``seg_*``: (H, W) geom ids (-1: no geom); ``rgb_*``: (H, W, 3) uint8.

    >>> seg = np.array([[1, 2], [2, -1]])
    >>> rgb = np.zeros((2, 2, 3), np.uint8)
    >>> changed_pixels(seg, np.array([[1, 1], [2, -1]]), rgb, rgb, {1}).tolist()
    [[False, True], [False, False]]
    """
    ids = np.fromiter(geoms, np.int64, len(geoms)) if geoms else np.zeros(0, np.int64)
    cue = np.isin(seg_before, ids) | np.isin(seg_at, ids)
    colour = np.abs(rgb_before.astype(np.int16) - rgb_at.astype(np.int16)).max(-1) > COLOUR_STEP
    return cue & ((seg_before != seg_at) | colour)


def changed_patches(changed: np.ndarray, patch: int, fraction: float) -> np.ndarray:
    """(H / patch, W / patch) bool: patches with at least ``fraction`` of their pixels changed.

    >>> m = np.zeros((4, 4), bool); m[0, 0] = m[0, 1] = m[3, 3] = True
    >>> changed_patches(m, 2, 0.5).tolist()
    [[True, False], [False, False]]
    """
    h, w = changed.shape
    if h % patch or w % patch:
        raise ChorusError(f"image {h}x{w} is not a whole number of {patch} px patches")
    counts = changed.reshape(h // patch, patch, w // patch, patch).sum(axis=(1, 3))
    return counts >= max(1.0, fraction * patch * patch)


def _subtree(model: mujoco.MjModel, root: int) -> set[int]:
    """Body ``root`` and every body below it."""
    out = set()
    for b in range(model.nbody):
        a = b
        while a not in (0, root):
            a = int(model.body_parentid[a])
        if a == root:
            out.add(b)
    return out


def cue_bodies(world, shows: tuple[str, ...]) -> set[int]:
    """Bodies of the named robots (their whole tree from the base) and named bodies (with their children)."""
    out: set[int] = set()
    for name in shows:
        root = mujoco.mj_name2id(
            world.model, mujoco.mjtObj.mjOBJ_BODY, f"{name}/base" if name in world.controllers else name
        )
        if root < 0:
            raise ChorusError(f"a cue shows '{name}', which is neither a robot nor a body of this scene")
        out |= _subtree(world.model, root)
    return out


def _qpos_of(model: mujoco.MjModel, bodies: set[int]) -> np.ndarray:
    """qpos indices of every joint on ``bodies``."""
    width = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
    idx: list[int] = []
    for j in range(model.njnt):
        if int(model.jnt_bodyid[j]) in bodies:
            a = int(model.jnt_qposadr[j])
            idx += range(a, a + width.get(int(model.jnt_type[j]), 1))
    return np.array(idx, np.int64)


def _views(world, robot: str, cameras: list[str], hw: tuple[int, int], data=None) -> dict[str, tuple]:
    """{camera: (rgb (H, W, 3), geom ids (H, W))} of one robot (``data``: another state to render)."""
    out = {}
    for c in cameras:
        rgb = world.render(f"{robot}/{c}", *hw, data=data)
        seg = world.render(f"{robot}/{c}", *hw, segmentation=True, data=data)
        ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        out[c] = (rgb, ids)
    return out


def _as_before(world, qpos_idx: np.ndarray, past: np.ndarray) -> mujoco.MjData:
    """A copy of the world's state with the cue bodies' joints set back to ``past``."""
    with world.lock:
        d = copy.copy(world.data)
    d.qpos[qpos_idx] = past
    mujoco.mj_kinematics(world.model, d)
    mujoco.mj_camlight(world.model, d)
    return d


def audit(
    task_name: str,
    *,
    episodes: int = 3,
    seed: int = 0,
    image_size: int = 64,
    patch: int = 16,
    lead_s: float = 1.0,
    patch_fraction: float = 1 / 16,
    cues: tuple[Cue, ...] | None = None,
) -> list[CueResult]:
    """Scripted episodes ``seed``.. of ``task_name`` with its cues (or ``cues``) -> one result per cue and
    episode. Views are rendered at ``image_size`` square (the policy's input) and cut into ``patch`` px
    patches."""
    from chorus.sim.tasks import TaskConfig, get_task
    from chorus.sim.team import SimTeam, run_episode, scripted_controllers

    cues = get_task(task_name).cues if cues is None else cues
    if not cues:
        raise ChorusError(f"task '{task_name}' declares no cues")
    if image_size % patch:
        raise ChorusError(f"an image of {image_size} px is not a whole number of {patch} px patches")
    hw = (image_size, image_size)
    results: list[CueResult] = []
    for s in range(seed, seed + episodes):
        team = SimTeam(get_task(task_name, TaskConfig(hw)), seed=s)
        try:
            missing = sorted({c.robot for c in cues} - set(team.handles))
            if missing:
                raise ChorusError(f"task '{task_name}' has no robot {missing} (robots: {sorted(team.handles)})")
            w = team.world
            cams = {c.robot: [k.name for k in team.handles[c.robot].spec.cameras] for c in cues}
            bodies = {c: cue_bodies(w, c.shows) for c in cues}
            geoms = {c: {g for g in range(w.model.ngeom) if int(w.model.geom_bodyid[g]) in bodies[c]} for c in cues}
            joints = {c: _qpos_of(w.model, bodies[c]) for c in cues}
            history: deque[tuple[float, np.ndarray]] = deque(maxlen=round(lead_s / SAMPLE_EVERY_S) + 4)
            fired: dict[Cue, CueResult] = {}
            watch = CueWatch(cues)

            def on_tick(
                t: float, tm, s=s, w=w, cams=cams, geoms=geoms, joints=joints, history=history, fired=fired,
                watch=watch,
            ) -> None:  # fmt: skip
                if not history or t - history[-1][0] >= SAMPLE_EVERY_S - 1e-9:
                    with w.lock:
                        history.append((t, w.data.qpos.copy()))
                for cue in watch.update(tm.task, w, t):
                    past = [q for tq, q in history if tq <= t - lead_s + 1e-9]
                    qpos = past[-1] if past else history[0][1]
                    # both renders from positions recomputed from qpos (after a step, the live data's poses
                    # are the step's start), so the only difference is the cue's bodies
                    now = _views(w, cue.robot, cams[cue.robot], hw, _as_before(w, joints[cue][:0], qpos[:0]))
                    before = _views(w, cue.robot, cams[cue.robot], hw, _as_before(w, joints[cue], qpos[joints[cue]]))
                    fired[cue] = CueResult(cue, s, t, _compare(before, now, geoms[cue], patch, patch_fraction))

            run_episode(team, scripted_controllers(team), on_tick=on_tick)
            results += [fired.get(c, CueResult(c, s, None, [])) for c in cues]
        finally:
            team.close()
    return results


def _compare(before: dict, now: dict, geoms: set[int], patch: int, fraction: float) -> list[CameraChange]:
    out = []
    ids = list(geoms)
    for cam, (rgb_a, seg_a) in now.items():
        rgb_b, seg_b = before[cam]
        changed = changed_pixels(seg_b, seg_a, rgb_b, rgb_a, geoms)
        mask = changed_patches(changed, patch, fraction)
        shown = int(np.isin(seg_a, ids).sum())
        out.append(CameraChange(cam, int(changed.sum()), int(mask.sum()), shown, rgb_b, rgb_a, changed, mask))
    return out


def summarize(results: list[CueResult]) -> list[dict]:
    """Per cue: episodes, how often the event happened, and per camera the median [min, max] of changed
    pixels and patches over the episodes where it did; whether every such episode passed."""
    rows = []
    for cue in dict.fromkeys(r.cue for r in results):
        mine = [r for r in results if r.cue == cue]
        happened = [r for r in mine if r.t is not None]
        cams: dict[str, dict[str, list[int]]] = {}
        for r in happened:
            for c in r.cameras:
                d = cams.setdefault(c.camera, {"pixels": [], "patches": []})
                d["pixels"].append(c.pixels)
                d["patches"].append(c.patches)
        rows.append(
            {
                "cue": cue.label,
                "shows": list(cue.shows),
                "episodes": len(mine),
                "happened": len(happened),
                "t_s": [r.t for r in happened],
                "cameras": {cam: {k: _spread(v) for k, v in d.items()} for cam, d in cams.items()},
                "passed": sum(r.passed for r in mine),
            }
        )
    return rows


def _spread(v: list[int]) -> dict[str, float]:
    return {"median": float(np.median(v)), "min": int(min(v)), "max": int(max(v))}


def picture(result: CueResult, path: Path) -> Path:
    """The waiting robot's views before and at the cue, changed pixels tinted and changed patches
    outlined (one row per camera)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    n = max(1, len(result.cameras))
    fig, axes = plt.subplots(n, 2, figsize=(5, 2.6 * n), squeeze=False)
    for i, c in enumerate(result.cameras):
        at = c.at.copy()
        at[c.changed] = (0.5 * at[c.changed] + [127, 0, 0]).astype(np.uint8)
        views = ((c.before, "cue bodies as 1 s before"), (at, f"at the cue ({result.t:.1f} s)"))
        for j, (img, title) in enumerate(views):
            ax = axes[i, j]
            ax.imshow(img, interpolation="nearest")
            ax.set_title(f"{c.camera}: {title}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        p = c.at.shape[0] // c.patch_mask.shape[0]
        for y, x in zip(*np.nonzero(c.patch_mask), strict=True):
            axes[i, 1].add_patch(Rectangle((x * p - 0.5, y * p - 0.5), p, p, fill=False, color="yellow", lw=1.2))
        axes[i, 1].set_xlabel(f"{c.pixels} px, {c.patches} patches changed", fontsize=8)
    fig.suptitle(f"{result.cue.label} (seed {result.seed})", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
