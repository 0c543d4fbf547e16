"""`chorus eval probe` on policies whose dependence is known: one that plans from its state only, one
that plans from its cameras only. The probe must tell them apart."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from chorus.errors import ChorusError
from chorus.eval.probes import probe
from chorus.sim.tasks import get_task


class _Reads:
    """A stand-in policy for basket_lift's ARX whose chunk's ee_x comes from one input only."""

    def __init__(self, source: str) -> None:
        placement = next(p for p in get_task("basket_lift").robots() if p.name == "arx")
        self.spec = placement.spec
        self.robots = {"arx": SimpleNamespace(spec=self.spec)}
        d = self.spec.state_dim
        state = SimpleNamespace(q01=np.full(d, -1.0), q99=np.full(d, 3.0))  # middle: 1.0 everywhere
        self.stats = {"arx": SimpleNamespace(state=state)}
        self.source = source
        self.x = self.spec.action_names.index("ee_x")

    def infer(self, robot: str, query: dict) -> np.ndarray:
        chunk = np.zeros((10, self.spec.action_dim), np.float32)  # (H, D)
        if self.source == "state":
            chunk[:, self.x] = float(np.asarray(query["state"]).sum())
        else:
            chunk[:, self.x] = float(np.mean([np.asarray(v, np.float32).mean() for v in query["images"].values()]))
        return chunk


def test_a_state_reading_policy_moves_with_a_blank_state_and_not_with_blank_cameras() -> None:
    rep = probe(_Reads("state"), "basket_lift", "arx", scenes=2, draws=2)
    assert rep.ends.shape == (2, 2, 2)
    assert np.all(rep.blank_cameras == 0.0)
    assert np.all(rep.blank_state > 0.0)
    assert np.all(rep.within == 0.0)  # the stand-in draws no noise
    assert "blank cameras move it 0.0 cm" in rep.lines()[0]


def test_a_camera_reading_policy_moves_with_blank_cameras_and_the_scene() -> None:
    rep = probe(_Reads("images"), "basket_lift", "arx", scenes=3, draws=1)
    assert np.all(rep.blank_state == 0.0)
    assert np.all(rep.blank_cameras > 0.0)
    assert rep.across[0] > 0.0  # the scenes' pictures differ, so do the plans


def test_probe_refuses_an_unknown_robot() -> None:
    with pytest.raises(ChorusError, match="knows no robot 'yam'"):
        probe(_Reads("state"), "basket_lift", "yam")
