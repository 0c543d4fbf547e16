"""Simulated heterogeneous teams in MuJoCo: robots, tasks, scripted teleoperators, recording.

Rendering is offscreen: MUJOCO_GL defaults to EGL (Mesa's software renderer on a CPU, the GPU's EGL
where there is one); set MUJOCO_GL=osmesa to use OSMesa instead. It must be chosen before MuJoCo loads.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
