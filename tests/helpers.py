"""Helpers the tests share."""

from __future__ import annotations

from pathlib import Path

import mujoco

from chorus.cli import main
from chorus.sim.team import SimTeam
from chorus.training.config import TrainConfig
from chorus.training.presets import get_preset


def run(capsys, *args) -> tuple[int, str, str]:
    """``chorus ARGS`` in-process -> (exit code, stdout, stderr)."""
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def debug(tmp_path: Path, name: str = "run", **changes) -> TrainConfig:
    """The debug preset writing its run under ``tmp_path/runs``, with ``changes``."""
    return get_preset("debug").replace(exp_name=name, runs_dir=str(tmp_path / "runs"), **changes)


def place_free_body(team: SimTeam, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Put a free-jointed body at ``pos`` with orientation ``quat`` (w, x, y, z), at rest, kinematics updated."""
    w = team.world
    adr = w.model.jnt_qposadr[w.model.body_jntadr[w.body_id(body)]]
    w.data.qpos[adr : adr + 3] = pos
    w.data.qpos[adr + 3 : adr + 7] = quat
    w.data.qvel[:] = 0
    mujoco.mj_forward(w.model, w.data)
