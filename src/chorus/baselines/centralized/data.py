"""The team as one robot: the centralized baseline's training data, written as an ordinary team dataset.

``write_centralized_team`` resamples every episode onto one shared clock (``chorus.data.centralized``:
the slowest robot's rate, or the fastest's) and records it as a one-robot team named ``team``: its state
and action are all robots' vectors concatenated (dims named ``<robot>.<dim>``), its cameras all robots'
cameras (``<robot>_<camera>``), its prompt names every robot, and where every robot records
``observation.environment_state`` (its look target) the joined frames carry them all
(``<robot>.<entry>``). Everything downstream (norm stats, delta actions, the trainer, checkpoints, the
server) then works on it unchanged; only deployment differs: the runtime gathers every robot's
observation for each query (``chorus.baselines.centralized.deploy``).
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from chorus.data.centralized import CentralizedConfig, CentralizedTeamDataset, RateMode
from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
from chorus.data.team import TeamDataset, TeamWriter
from chorus.embodiments import Camera, EmbodimentSpec
from chorus.errors import ChorusError

TEAM_ROBOT = "team"


def camera_name(robot: str, camera: str) -> str:
    return f"{robot}_{camera}"


def joint_spec(team: TeamDataset, rate: float, mode: RateMode) -> EmbodimentSpec:
    """One embodiment for the whole team at ``rate``: concatenated layouts, every robot's cameras."""
    action, state, cameras = [], [], []
    for r in team.robots:
        action += [dataclasses.replace(d, name=f"{r.name}.{d.name}") for d in r.spec.action]
        state += [dataclasses.replace(d, name=f"{r.name}.{d.name}") for d in r.spec.state]
        cameras += [Camera(camera_name(r.name, c.name), c.height, c.width) for c in r.spec.cameras]
    if float(rate) != int(rate):
        raise ChorusError(f"the shared rate {rate:g} Hz is not a whole number; LeRobot datasets need one")
    members = ", ".join(f"{r.name} {r.spec.token}" for r in team.robots)
    return EmbodimentSpec(
        name=TEAM_ROBOT,
        variant=mode,
        token="<Team>",
        control_hz=float(rate),
        action=tuple(action),
        state=tuple(state),
        cameras=tuple(cameras),
        description=f"the whole team as one robot ({members}), {mode}d to {rate:g} Hz",
        metadata={"members": [r.name for r in team.robots], "member_specs": {r.name: r.spec.key for r in team.robots}},
    )


def joint_env_state_names(team: TeamDataset) -> list[str] | None:
    """The joined team's ``observation.environment_state`` entries, ``<robot>.<entry>`` in robot order, where
    every robot records one (a member's look target stays its own, in its own frame); else None."""
    if not all(r.dataset.env_state_names for r in team.robots):
        return None
    return [f"{r.name}.{n}" for r in team.robots for n in r.dataset.env_state_names]


def write_centralized_team(
    source: str | Path,
    out: str | Path,
    *,
    rate: RateMode = "downsample",
    interpolation: str = "hold",
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Resample the team at ``source`` onto one clock and write it as the one-robot team ``out`` (with its
    norm stats). Interrupted writes leave no half dataset behind: ``out`` is replaced whole."""
    team = TeamDataset(source)
    view = CentralizedTeamDataset(
        team,
        compute_team_stats(team),
        CentralizedConfig(rate=rate, interpolation=interpolation, horizon=1),  # type: ignore[arg-type]
        frame_source="memory",  # decode each episode once, not per tick
    )
    spec = joint_spec(team, view.rate, rate)
    out = Path(out)
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    roles = "; ".join(f"{r.name} {r.entry.role}" for r in team.robots)
    robots = [(TEAM_ROBOT, spec, f"you control {roles}")]
    env_names = joint_env_state_names(team)
    writer = TeamWriter.create(
        tmp, team=f"{team.name}-centralized", task=team.manifest.task, robots=robots, env_state_names=env_names
    )
    for e in view.episodes:
        _, n = view.windows[e]
        ep = writer.start_episode()
        for k in range(n):
            raw = view.raw_tick(e, k)
            images = {camera_name(r, c): img for r, views in raw["images"].items() for c, img in views.items()}
            state = [raw["state"][r.name] for r in team.robots]
            env = None if env_names is None else np.concatenate([raw["env_state"][r.name] for r in team.robots])
            ep[TEAM_ROBOT].add_frame(
                state=np.concatenate(state), action=raw["actions"][0], images=images, env_state=env
            )
        writer.save_episode(ep, start_time={TEAM_ROBOT: 0.0})
        view.frames.clear()
        if progress is not None:
            progress(1)
    save_stats(tmp / NORM_STATS_NAME, compute_team_stats(writer.finalize()))
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out
