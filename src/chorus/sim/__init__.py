"""Simulated heterogeneous teams in MuJoCo: robots, tasks, scripted teleoperators, recording.

Rendering is offscreen: MUJOCO_GL defaults to EGL (Mesa's software renderer on a CPU, the GPU's EGL
where there is one); set MUJOCO_GL=osmesa to use OSMesa instead. MuJoCo reads it when it is first
imported: import chorus.sim before mujoco, or set MUJOCO_GL yourself.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
