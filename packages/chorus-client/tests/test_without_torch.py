"""The robot side installs without the ML stack: importing and using chorus_client loads neither torch
nor the chorus package."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import sys
import numpy as np
import chorus_client
from chorus_client import ChunkExecutor, packb, unpackb
assert np.array_equal(unpackb(packb({"a": np.ones(3)}))["a"], np.ones(3))
ex = ChunkExecutor(lambda obs: np.zeros((5, 2), np.float32), hz=10, execute=3, low=[-1, -1], high=[1, 1])
ex.tick({})
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "chorus", "transformers", "mujoco"))
print(",".join(heavy))
"""


def test_importing_and_using_the_client_loads_no_torch() -> None:
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
