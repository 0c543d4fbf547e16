"""What a simulated team task is: a scene, the team, per-episode randomisation, scripted operators, and
scoring with the paper's half credit. Tasks know nothing about policies or methods."""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from chorus.embodiments import Camera, EmbodimentSpec, get_embodiment
from chorus.errors import ChorusError, did_you_mean
from chorus.sim.cue import Cue
from chorus.sim.world import OVERVIEW_POS, OVERVIEW_TARGET, RobotPlacement, SimWorld

TABLE_Z = 0.45  # table top height, m
TABLE_HALF = (0.45, 0.22)  # table half extents (x, y), m: narrow enough for both arms to reach across


def table_xml(rgba: str = "0.62 0.47 0.33 1") -> str:
    hx, hy = TABLE_HALF
    return (
        f'<body name="table" pos="0 0 {TABLE_Z / 2}"><geom name="table" type="box" size="{hx} {hy} {TABLE_Z / 2}" '
        f'rgba="{rgba}" contype="1" conaffinity="1" friction="0.8 0.01 0.001"/></body>'
    )


def basket_xml(
    pos: tuple[float, float, float],
    half: tuple[float, float, float],
    *,
    handles: tuple[str, str] = ("handle_neg", "handle_pos"),
    handle_out: float = 0.06,
    handle_z: float = 0.08,
    handle_half_length: float = 0.05,
    bottom_mass: float = 0.25,
) -> str:
    """A free basket body: bottom, four walls (half extents ``half``: x, y, wall half height) and a handle
    bar beyond each y wall (geoms named ``handles`` = (-y side, +y side)), each on two struts at its ends."""
    hx, hy, hz = half
    wall = 0.006
    parts = ""
    for name, sgn in zip(handles, (-1, 1), strict=True):
        strut_y = sgn * (hy + handle_out / 2)
        parts += f"""
  <geom name="{name}" type="box" size="{handle_half_length} 0.011 0.011" pos="0 {sgn * (hy + handle_out)} {handle_z}"
        rgba="0.95 0.95 0.2 1" mass="0.05" friction="1.5 0.02 0.002" condim="4"/>"""
        for sx in (handle_half_length - 0.005, 0.005 - handle_half_length):
            parts += f"""
  <geom type="box" size="0.008 {handle_out / 2} 0.008" pos="{sx} {strut_y} {handle_z}" rgba="0.9 0.9 0.2 1"
        mass="0.01"/>"""
    c = "0.6 0.35 0.18 1"
    return f"""
<body name="basket" pos="{pos[0]} {pos[1]} {pos[2]}">
  <freejoint/>
  <geom name="basket_bottom" type="box" size="{hx} {hy} 0.006" pos="0 0 0" rgba="0.55 0.3 0.15 1" mass="{bottom_mass}"/>
  <geom name="basket_wall_n" type="box" size="{hx} {wall} {hz}" pos="0 {hy} {hz}" rgba="{c}" mass="0.05"/>
  <geom name="basket_wall_s" type="box" size="{hx} {wall} {hz}" pos="0 {-hy} {hz}" rgba="{c}" mass="0.05"/>
  <geom name="basket_wall_e" type="box" size="{wall} {hy} {hz}" pos="{hx} 0 {hz}" rgba="{c}" mass="0.04"/>
  <geom name="basket_wall_w" type="box" size="{wall} {hy} {hz}" pos="{-hx} 0 {hz}" rgba="{c}" mass="0.04"/>{parts}
</body>"""


def sim_spec(
    key: str,
    *,
    control_hz: float | None = None,
    image_hw: tuple[int, int] = (64, 64),
    cameras: tuple[str, ...] = ("top", "wrist"),
) -> EmbodimentSpec:
    """A registered embodiment with the simulator's cameras (and a task's control rate)."""
    spec = get_embodiment(key).with_cameras(*(Camera(c, image_hw[0], image_hw[1]) for c in cameras))
    return dataclasses.replace(spec, control_hz=control_hz) if control_hz else spec


@dataclass(frozen=True)
class TaskConfig:
    image_hw: tuple[int, int] = (64, 64)  # every robot camera's resolution
    distractors: bool = False  # evaluation-only clutter, absent from demonstrations
    perturb: str | None = None  # teammate perturbation (paper Q2): "left" | "right", tasks that support it


def in_arm_frame(world: SimWorld, robot: str, point: np.ndarray) -> np.ndarray:
    """A world point (m, (3,)) in ``robot``'s arm mount frame: the frame of its end-effector actions."""
    o, r = world.controllers[robot].base_frame(world.data)
    return r.T @ (np.asarray(point, np.float64) - o)


class Task(ABC):
    """One collaborative task. Subclasses set ``name``, ``task_text``, ``horizon_s`` and implement the rest."""

    name: str = ""
    task_text: str = ""  # the language instruction shared by the team
    horizon_s: float = 20.0  # episode length in simulated seconds (slack for late teammates)
    #: Seconds of each action chunk a robot executes before the next one takes over (paper App. B: 4/3 s,
    #: i.e. 40 actions at 30 Hz and 20 at 15 Hz; its basket task runs 30 at 10 Hz). Tasks may override it.
    execution_s: float = 4.0 / 3.0
    perturbations: tuple[str, ...] = ()  # values of TaskConfig.perturb this task implements
    #: Demonstrations stop this many seconds after the task succeeds, as an operator stops recording once the
    #: job is done; None records the whole horizon. Rollouts always run the whole horizon.
    record_tail_s: float | None = None
    #: Raised whenever the scripted demonstrator changes what it records: cached demonstrations and the
    #: models and results made from them are keyed by it (the experiment harness).
    revision: int = 1
    #: The video's third-person camera: (position, target), world frame, m.
    overview: tuple[tuple[float, float, float], tuple[float, float, float]] = (OVERVIEW_POS, OVERVIEW_TARGET)

    def __init__(self, config: TaskConfig | None = None) -> None:
        self.config = config or TaskConfig()
        p = self.config.perturb
        if p is not None and p not in self.perturbations:
            offered = f"it offers {list(self.perturbations)}" if self.perturbations else "it has none"
            raise ChorusError(f"task '{self.name}' has no perturbation '{p}' ({offered})")
        self.outcome: dict[str, bool] = {}

    def placement(self, name: str, key: str, hz: float, pos: tuple[float, float], yaw: float) -> RobotPlacement:
        """A team member: simulated body ``name``'s kind (the embodiment's name), its spec at ``hz`` with the
        configured cameras, its start pose."""
        spec = sim_spec(key, control_hz=hz, image_hw=self.config.image_hw)
        return RobotPlacement(name, spec.name, spec, pos, yaw)

    def configure_episode(self, rng: np.random.Generator) -> None:  # noqa: B027 (optional hook)
        """Draw per-episode choices that change the team's placement (called before ``robots``)."""

    @abstractmethod
    def robots(self) -> list[RobotPlacement]:
        """The team, with specs at this task's rates and the configured camera resolution."""

    @abstractmethod
    def roles(self) -> dict[str, str]:
        """Per robot, the role text of its identity prompt."""

    @abstractmethod
    def scene(self, rng: np.random.Generator) -> str:
        """MJCF bodies of the scene for one episode (object placement varies with ``rng``)."""

    @abstractmethod
    def operators(self, world: SimWorld, rng: np.random.Generator) -> dict[str, object]:
        """Scripted operators: objects with ``action(t) -> np.ndarray`` per robot."""

    @abstractmethod
    def track(self, world: SimWorld) -> None:
        """Update ``self.outcome`` (events seen so far) from the world; called every control tick."""

    @abstractmethod
    def score(self) -> float:
        """1, 0.5 or 0 from ``self.outcome`` (the paper's half credit)."""

    #: Per robot, the outcome event that says it got hold of its object (what `chorus eval grasps` counts).
    grasp_events: ClassVar[dict[str, str]] = {}

    def grasp_target(self, world: SimWorld, robot: str) -> np.ndarray:
        """Where ``robot``'s hand should be when it grasps (world frame, m): its handle, its grasp point."""
        raise ChorusError(f"task '{self.name}' declares no grasp target for '{robot}'")

    def look_target(self, world: SimWorld, robot: str) -> np.ndarray | None:
        """What ``robot`` has to find in its cameras: its grasp target in its arm mount's frame (the frame of
        its end-effector actions), m, (3,); None for a task without grasp targets. Recorded as
        ``observation.environment_state`` (never sent to a policy); training can make the image tokens read
        it out (``--look-weight``)."""
        if robot not in self.grasp_events:
            return None
        return in_arm_frame(world, robot, self.grasp_target(world, robot))

    #: The robots whose demonstrator can miss a grasp on purpose and retry (a script with ``MISSES``;
    #: ``chorus sim collect --retry-share``).
    retries: ClassVar[tuple[str, ...]] = ()

    #: What each waiting robot waits for and what shows it (`chorus sim cues` audits them).
    cues: ClassVar[tuple[Cue, ...]] = ()

    def cue_event(self, world: SimWorld, event: str) -> bool:
        """Whether a cue's event holds now (a predicate on the world, never on a script's phase)."""
        raise ChorusError(f"task '{self.name}' has no cue event '{event}'")

    def workspace_geoms(self, world: SimWorld) -> set[int]:
        """Geoms of the task objects a robot's views must keep in sight."""
        return set()

    def watches(self, robot: str, team: list[str]) -> list[str]:
        """The teammates ``robot``'s operator keeps in view (the collection rule): all of them by default."""
        return [m for m in team if m != robot]

    def reset_outcome(self) -> None:
        self.outcome = {}


_TASKS: dict[str, type[Task]] = {}


def register_task(cls: type[Task]) -> type[Task]:
    if cls.name in _TASKS:
        raise ChorusError(f"task '{cls.name}' is already registered")
    _TASKS[cls.name] = cls
    return cls


def get_task(name: str, config: TaskConfig | None = None) -> Task:
    if name not in _TASKS:
        raise ChorusError(f"unknown task '{name}'{did_you_mean(name, _TASKS)}; tasks: {', '.join(sorted(_TASKS))}")
    return _TASKS[name](config)


def list_tasks() -> list[str]:
    return sorted(_TASKS)
