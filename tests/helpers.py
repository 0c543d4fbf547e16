"""Helpers the tests share."""

from __future__ import annotations

import mujoco

from chorus.sim.team import SimTeam


def place_free_body(team: SimTeam, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Put a free-jointed body at ``pos`` with orientation ``quat`` (w, x, y, z), at rest, kinematics updated."""
    w = team.world
    adr = w.model.jnt_qposadr[w.model.body_jntadr[w.body_id(body)]]
    w.data.qpos[adr : adr + 3] = pos
    w.data.qpos[adr + 3 : adr + 7] = quat
    w.data.qvel[:] = 0
    mujoco.mj_forward(w.model, w.data)
