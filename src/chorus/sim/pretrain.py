"""Single-robot tasks for every embodiment: the stand-in for π0.5's large single-robot pretraining data.

No weights can be downloaded here, so the tiny backbone learns its visuomotor priors from these:
reach a target, pick and place an object, push an object to a goal, open a drawer — each with random
object shapes, colours, placements and a language instruction. A robot works alone at its own control
rate on a desk unlike any team task's scene (no basket, book or tape; another desk colour).

``chorus sim collect-pretrain --episodes-per-task N --out DIR`` writes one LeRobot v3 dataset per
embodiment (``DIR/<embodiment name>/``), one task text per episode, as a single-robot corpus
(``DIR/corpus.json``, see :mod:`chorus.data.corpus`) with its norm stats; every frame also records what
the robot has to find (``observation.environment_state``, :meth:`SoloTask.look_target`), for the
image read-out (``--look-weight``).

:class:`SoloScene` varies how hard finding is: ``object_scale`` grows the object to find (the reach ball,
the object to pick or push) in every camera, and ``distractors`` puts that many other-coloured objects of
the same kind on the desk, so the instruction's colour word names one of several places and only the
pixels say which; ``colour_words=False`` takes the colours out of the instructions instead ("reach the
ball"), so that with one object to find no word can stand for where it is. The default scene is the
original corpus, draw for draw.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chorus.data.corpus import SoloCorpus, write_corpus_manifest
from chorus.data.lerobot_v3 import LeRobotV3Writer
from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
from chorus.errors import ChorusError, did_you_mean, require_new_dir
from chorus.sim.collect import LOOK_TARGET_NAMES
from chorus.sim.solo_scene import SoloScene
from chorus.sim.tasks.base import TABLE_Z, Task, TaskConfig, in_arm_frame, table_xml
from chorus.sim.team import SimTeam, run_episode, scripted_controllers
from chorus.sim.teleop import Operator, off, random_style
from chorus.sim.world import RobotPlacement, SimWorld

EMBODIMENTS = {"kinova": "kinova/mobile", "arx": "arx/mobile", "yam": "yam/mobile"}
FAMILIES = ("reach", "pick_place", "push", "drawer")
COLOURS = {
    "red": "0.85 0.15 0.15 1",
    "green": "0.15 0.7 0.2 1",
    "blue": "0.15 0.3 0.85 1",
    "yellow": "0.9 0.85 0.1 1",
    "purple": "0.55 0.2 0.7 1",
    "orange": "0.95 0.5 0.1 1",
    "white": "0.95 0.95 0.95 1",
    "black": "0.1 0.1 0.1 1",
}
SHAPES = ("block", "cylinder", "bar")
_COLOUR_WORD = re.compile(r"\b(" + "|".join(COLOURS) + r") ")
DESK_RGBA = "0.45 0.5 0.55 1"  # grey-blue: no team task uses this desk


def _shape_xml(shape: str, rgba: str, rng: np.random.Generator, scale: float = 1.0) -> tuple[str, float]:
    """-> geom attributes and the object's half height (every size times ``scale``)."""
    if shape == "block":
        s = float(rng.uniform(0.018, 0.024)) * scale
        return f'type="box" size="{s} {s} {s}" rgba="{rgba}"', s
    if shape == "cylinder":
        r, h = float(rng.uniform(0.016, 0.022)) * scale, float(rng.uniform(0.022, 0.03)) * scale
        return f'type="cylinder" size="{r} {h}" rgba="{rgba}"', h
    hx, hy, hz = float(rng.uniform(0.03, 0.045)) * scale, float(rng.uniform(0.014, 0.018)) * scale, 0.02 * scale
    return f'type="box" size="{hx} {hy} {hz}" rgba="{rgba}"', hz


@dataclass
class _Layout:
    colour: str = ""
    shape: str = ""
    goal_colour: str = ""
    obj: tuple[float, float] = (0.0, 0.0)
    goal: tuple[float, float] = (0.0, 0.0)
    half_height: float = 0.02
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))
    distractors: list[tuple[str, np.ndarray]] = field(default_factory=list)  # (colour, world position)


class SoloTask(Task):
    """One robot, one skill. Not a team task: not in the team task registry."""

    horizon_s = 12.0

    def __init__(
        self, embodiment: str, family: str, config: TaskConfig | None = None, scene: SoloScene | None = None
    ) -> None:
        if embodiment not in EMBODIMENTS:
            raise ChorusError(f"unknown embodiment '{embodiment}'{did_you_mean(embodiment, EMBODIMENTS)}")
        if family not in FAMILIES:
            raise ChorusError(f"unknown pretraining task '{family}'{did_you_mean(family, FAMILIES)}")
        super().__init__(config)
        self.embodiment, self.family = embodiment, family
        self.solo_scene = scene or SoloScene()
        self.name = f"{family}_{embodiment}"
        self.layout = _Layout()
        self.task_text = ""

    def robots(self) -> list[RobotPlacement]:
        key = EMBODIMENTS[self.embodiment]
        from chorus.embodiments import get_embodiment

        return [self.placement(self.embodiment, key, get_embodiment(key).control_hz, (0.0, -0.47), math.pi / 2)]

    def roles(self) -> dict[str, str]:
        return {self.embodiment: "you work alone"}

    # ------------------------------------------------------------------------------------------- scene
    def scene(self, rng: np.random.Generator) -> str:
        xml = self._scene(rng)
        if not self.solo_scene.colour_words:
            self.task_text = _COLOUR_WORD.sub("", self.task_text)
        return xml

    def _scene(self, rng: np.random.Generator) -> str:
        lay = self.layout = _Layout()
        names = list(COLOURS)
        lay.colour, lay.goal_colour = (str(c) for c in rng.choice(names, 2, replace=False))
        lay.shape = str(rng.choice(SHAPES))
        lay.obj = (float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.12, 0.02)))
        desk = table_xml(DESK_RGBA)
        k = self.solo_scene.object_scale
        if self.family == "reach":
            lay.target = np.array(
                [rng.uniform(-0.15, 0.15), rng.uniform(-0.14, 0.05), TABLE_Z + rng.uniform(0.08, 0.2)]
            )
            self.task_text = f"reach the {lay.colour} ball"
            r = 0.02 * k
            balls = [("target", lay.colour, lay.target)]
            for i, (c, p) in enumerate(self._distractors(rng, exclude={lay.colour}, apart=max(0.08, 2.5 * r))):
                balls.append((f"distractor{i}", c, p))
            return desk + "".join(
                f"""
<geom name="{n}" type="sphere" size="{r}" pos="{p[0]} {p[1]} {p[2]}" rgba="{COLOURS[c]}"
      contype="0" conaffinity="0"/>"""
                for n, c, p in balls
            )
        if self.family in ("pick_place", "push"):
            geom, lay.half_height = _shape_xml(lay.shape, COLOURS[lay.colour], rng, k)
            if self.family == "pick_place":
                while True:
                    lay.goal = (float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.12, 0.02)))
                    if math.dist(lay.goal, lay.obj) > 0.12:
                        break
                self.task_text = f"pick up the {lay.colour} {lay.shape} and put it on the {lay.goal_colour} square"
            else:  # push straight along x: the goal shares the object's y
                lay.obj = (float(np.clip(lay.obj[0], -0.1, 0.1)), lay.obj[1])
                lay.goal = (lay.obj[0] + float(rng.choice([-1, 1]) * rng.uniform(0.1, 0.14)), lay.obj[1])
                self.task_text = f"push the {lay.colour} {lay.shape} onto the {lay.goal_colour} square"
            others = ""
            for i, (c, p) in enumerate(self._distractors(rng, exclude={lay.colour, lay.goal_colour}, apart=0.09)):
                g, h = _shape_xml(str(rng.choice(SHAPES)), COLOURS[c], rng, k)
                others += f"""
<body name="distractor{i}" pos="{p[0]} {p[1]} {TABLE_Z + h + 0.001}">
  <freejoint/><geom name="distractor{i}" {g} mass="0.08" friction="1.3 0.05 0.002" condim="4"/>
</body>"""
            return f"""{desk}
<geom name="goal" type="box" size="0.045 0.045 0.001" pos="{lay.goal[0]} {lay.goal[1]} {TABLE_Z + 0.001}"
      rgba="{COLOURS[lay.goal_colour]}" contype="0" conaffinity="0"/>
<body name="object" pos="{lay.obj[0]} {lay.obj[1]} {TABLE_Z + lay.half_height + 0.001}">
  <freejoint/><geom name="object" {geom} mass="0.08" friction="1.3 0.05 0.002" condim="4"/>
</body>{others}"""
        # drawer: a cabinet on the desk, the drawer slides out toward the robot
        cx = float(rng.uniform(-0.1, 0.1))
        lay.obj = (cx, 0.02)
        self.task_text = f"open the drawer with the {lay.colour} handle"
        return f"""{desk}
<body name="cabinet" pos="{cx} 0.08 {TABLE_Z + 0.06}">
  <geom type="box" size="0.1 0.08 0.005" pos="0 0 0.055" rgba="0.55 0.45 0.35 1"/>
  <geom type="box" size="0.1 0.08 0.005" pos="0 0 -0.055" rgba="0.55 0.45 0.35 1"/>
  <geom type="box" size="0.005 0.08 0.06" pos="0.1 0 0" rgba="0.55 0.45 0.35 1"/>
  <geom type="box" size="0.005 0.08 0.06" pos="-0.1 0 0" rgba="0.55 0.45 0.35 1"/>
  <geom type="box" size="0.1 0.005 0.06" pos="0 0.08 0" rgba="0.55 0.45 0.35 1"/>
  <body name="drawer" pos="0 0 0">
    <joint name="drawer" type="slide" axis="0 -1 0" range="0 0.14" damping="3" frictionloss="0.3"/>
    <geom type="box" size="0.09 0.075 0.004" pos="0 0 -0.045" rgba="0.7 0.6 0.45 1" mass="0.2"/>
    <geom type="box" size="0.092 0.005 0.048" pos="0 -0.08 0" rgba="0.7 0.6 0.45 1" mass="0.1"/>
    <geom name="drawer_handle" type="box" size="0.035 0.01 0.01" pos="0 -0.135 0.02" rgba="{COLOURS[lay.colour]}"
          mass="0.02" friction="1.5 0.05 0.002" condim="4"/>
    <geom type="box" size="0.006 0.025 0.006" pos="0.028 -0.105 0.02" rgba="{COLOURS[lay.colour]}" mass="0.005"/>
    <geom type="box" size="0.006 0.025 0.006" pos="-0.028 -0.105 0.02" rgba="{COLOURS[lay.colour]}" mass="0.005"/>
  </body>
</body>"""

    def _distractors(
        self, rng: np.random.Generator, *, exclude: set[str], apart: float
    ) -> list[tuple[str, np.ndarray]]:
        """``SoloScene.distractors`` other-coloured places, each ``apart`` (m) from the object to find, its
        goal, the path a push sweeps and each other. Draws nothing when there are none (the default scene
        is the original corpus, draw for draw)."""
        lay, n = self.layout, self.solo_scene.distractors
        if n == 0:
            return []
        colours = [str(c) for c in rng.choice([c for c in COLOURS if c not in exclude], n, replace=False)]
        if self.family == "reach":
            keep = [lay.target]
        else:
            keep = [np.array([*lay.obj, 0.0]), np.array([*lay.goal, 0.0])]
            keep += [np.array([x, lay.obj[1], 0.0]) for x in np.linspace(lay.obj[0], lay.goal[0], 5)]
        for _ in range(200):
            if self.family == "reach":
                p = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.14, 0.05), TABLE_Z + rng.uniform(0.08, 0.2)])
            else:
                p = np.array([rng.uniform(-0.18, 0.18), rng.uniform(-0.14, 0.04), 0.0])
            if all(np.linalg.norm(p - q) >= apart for q in keep):
                keep.append(p)
                lay.distractors.append((colours[len(lay.distractors)], p))
                if len(lay.distractors) == n:
                    return lay.distractors
        raise ChorusError(f"no room on the desk for {n} distractors {apart:.2f} m apart; ask for fewer")

    # ------------------------------------------------------------------------------------------- scoring
    def workspace_geoms(self, world: SimWorld) -> set[int]:
        return {world.geom_id("table")}

    def track(self, world: SimWorld) -> None:
        o, lay = self.outcome, self.layout
        if self.family == "reach":
            ee, _ = world.controllers[self.embodiment].ee_world(world.data)
            o["done"] = bool(np.linalg.norm(ee - lay.target) < 0.02)
        elif self.family in ("pick_place", "push"):
            p = world.data.xpos[world.body_id("object")]
            tol = 0.04
            resting = p[2] < TABLE_Z + lay.half_height + 0.01
            o["done"] = bool(resting and abs(p[0] - lay.goal[0]) < tol and abs(p[1] - lay.goal[1]) < tol)
        else:
            o["done"] = bool(world.data.qpos[world.model.joint("drawer").qposadr[0]] > 0.08)

    def score(self) -> float:
        return 1.0 if self.outcome.get("done", False) else 0.0

    def look_target(self, world: SimWorld, robot: str) -> np.ndarray:
        """What the robot has to find, in its arm mount's frame (m, (3,)), as the team tasks' grasp targets:
        the ball to reach, the object to pick or push (where it is now), the drawer's handle."""
        if self.family == "reach":
            p = self.layout.target
        elif self.family in ("pick_place", "push"):
            p = world.data.xpos[world.body_id("object")]
        else:
            p = world.data.geom_xpos[world.geom_id("drawer_handle")]
        return in_arm_frame(world, robot, p)

    def operators(self, world: SimWorld, rng: np.random.Generator) -> dict[str, object]:
        return {self.embodiment: _SoloScript(self, world, Operator(world, self.embodiment, random_style(rng), rng))}


class _SoloScript:
    def __init__(self, task: SoloTask, world: SimWorld, op: Operator) -> None:
        self.task, self.world, self.op = task, world, op
        self.steps = self._plan()
        self.k = -1

    def _plan(self) -> list[tuple[np.ndarray, float, float]]:
        """Waypoints: (world position, gripper, dwell s)."""
        lay, f = self.task.layout, self.task.family
        if f == "reach":
            t = lay.target
            return [(t + off(0, 0, 0.06), 0.0, 0.0), (t, 0.0, 2.0)]
        if f == "drawer":
            h = self.world.data.geom_xpos[self.world.geom_id("drawer_handle")].copy()
            return [
                (h + off(0, 0, 0.08), 0.5, 0.0),
                (h + off(0, 0, 0.002), 0.5, 0.1),
                (h + off(0, 0, 0.002), 1.0, 0.6),
                (h + off(0, -0.12, 0.002), 1.0, 0.3),
                (h + off(0, -0.12, 0.002), 0.0, 0.5),
                (h + off(0, -0.12, 0.08), 0.0, 1.0),
            ]
        p = np.array([lay.obj[0], lay.obj[1], TABLE_Z + lay.half_height])
        g = np.array([lay.goal[0], lay.goal[1], TABLE_Z + lay.half_height])
        if f == "pick_place":
            grasp = p + off(0, 0, max(lay.half_height - 0.025, -0.005))
            place = g + off(0, 0, max(lay.half_height - 0.025, -0.005) + 0.006)
            return [
                (grasp + off(0, 0, 0.08), 0.0, 0.0),
                (grasp, 0.0, 0.1),
                (grasp, 1.0, 0.6),
                (grasp + off(0, 0, 0.1), 1.0, 0.0),
                (place + off(0, 0, 0.1), 1.0, 0.0),
                (place, 1.0, 0.2),
                (place, 0.0, 0.5),
                (place + off(0, 0, 0.08), 0.0, 1.0),
            ]
        # push: closed gripper behind the object, slide it along x onto the goal
        side = np.sign(g[0] - p[0])
        behind = p + off(-side * (0.06), 0, -lay.half_height + 0.012)
        end = g + off(-side * 0.045, 0, -lay.half_height + 0.012)
        return [
            (behind + off(0, 0, 0.1), 1.0, 0.0),
            (behind, 1.0, 0.2),
            (end, 1.0, 0.3),
            (end + off(0, 0, 0.08), 1.0, 1.0),
        ]

    def action(self, t: float) -> np.ndarray:
        op = self.op
        if self.k == -1 and t >= op.style.delay:
            self.k = 0
            pos, grip, _ = self.steps[0]
            op.grip = grip
            op.aim(pos, via_height=pos[2])
            op.set_phase("step0", t)
        elif 0 <= self.k < len(self.steps):
            pos, grip, dwell = self.steps[self.k]
            if op.at_goal(0.008) or op.elapsed(t) > 4.0:
                op.grip = grip
                if op.elapsed(t) > dwell + (0.3 if grip != self.steps[self.k - 1][1] else 0.0):
                    self.k += 1
                    if self.k < len(self.steps):
                        if self.task.family == "push":
                            op.style.speed = min(op.style.speed, 0.08)  # slide it, do not shove it
                        op.aim(self.steps[self.k][0])
                        op.set_phase(f"step{self.k}", t)
        return op.action(t)


def collect_pretrain(
    out: str | Path,
    *,
    episodes_per_task: int,
    embodiments: tuple[str, ...] = tuple(EMBODIMENTS),
    families: tuple[str, ...] = FAMILIES,
    seed: int = 0,
    image_hw: tuple[int, int] = (64, 64),
    scene: SoloScene | None = None,
    progress=None,
) -> dict[str, dict[str, int]]:
    """Record successful scripted episodes: one LeRobot v3 dataset per embodiment. -> kept/tried counts."""
    out = Path(out)
    scene = scene or SoloScene()
    if episodes_per_task < 1:
        raise ChorusError("episodes-per-task must be at least 1")
    require_new_dir(out)
    counts: dict[str, dict[str, int]] = {}
    entries = []
    for e in embodiments:
        probe = SoloTask(e, families[0], TaskConfig(image_hw))
        spec = probe.robots()[0].spec
        entries.append((e, spec, probe.roles()[e]))
        writer = LeRobotV3Writer.for_spec(out / e, spec, env_state_names=list(LOOK_TARGET_NAMES))
        for f in families:
            kept = tried = 0
            while kept < episodes_per_task and tried < 2 * episodes_per_task + 3:
                task = SoloTask(e, f, TaskConfig(image_hw), scene)
                team = SimTeam(task, seed=seed + 1000 * FAMILIES.index(f) + tried)
                try:
                    res = run_episode(team, scripted_controllers(team), record=True)
                finally:
                    team.close()
                tried += 1
                if res.score >= 1.0:
                    buf = writer.start_episode(task.task_text)
                    res.recordings[e].write_to(buf)
                    writer.save_episode(buf)
                    kept += 1
                if progress is not None:
                    progress(e, f, kept, tried)
            counts.setdefault(e, {})[f] = kept
            counts[e][f"{f}_tried"] = tried
        writer.finalize()
    write_corpus_manifest(out, "pretrain", entries, scene=dataclasses.asdict(scene))
    corpus = SoloCorpus(out)
    save_stats(out / NORM_STATS_NAME, compute_team_stats(corpus))
    return counts
