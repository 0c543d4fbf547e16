"""The cue audit (`chorus sim cues`): what a waiting robot's own cameras show of its cue, its own motion
excluded, on cases whose answer is known; and every task's cues are well declared."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chorus.cli import main
from chorus.errors import ChorusError
from chorus.sim.cues import MIN_PATCHES, Cue, audit, summarize
from chorus.sim.tasks import get_task, list_tasks


def test_a_static_body_shows_nothing_and_a_moving_teammate_does() -> None:
    cues = (
        Cue("arx", "kinova_holds", ("table",)),  # never moves
        Cue("arx", "kinova_holds", ("kinova",)),  # its arm reaches and closes during that second
        Cue("arx", "kinova_holds", ("basket",)),  # barely moves before the lift, however the ARX moves
    )
    table, kinova, basket = audit("basket_lift", episodes=1, seed=0, cues=cues)
    assert table.t is not None and table.t == kinova.t == basket.t  # the same event, the same tick
    assert {c.camera for c in table.cameras} == {"top", "wrist"}
    assert all(c.pixels == 0 and c.patches == 0 for c in table.cameras) and not table.passed
    top = next(c for c in kinova.cameras if c.camera == "top")
    assert top.pixels > 10 and top.cue_pixels > top.pixels / 2
    # the ARX's own descent moves its wrist view by hundreds of pixels; none of that is the cue's
    wrist = next(c for c in basket.cameras if c.camera == "wrist")
    assert wrist.cue_pixels > 200 and wrist.pixels < 50
    assert all(c.changed.shape == (64, 64) and c.patch_mask.shape == (4, 4) for c in kinova.cameras)
    assert all(c.patches == int(c.patch_mask.sum()) for c in kinova.cameras)


def test_an_event_that_never_happens_fails_and_bad_declarations_are_errors() -> None:
    with pytest.raises(ChorusError, match="no cue event 'nothing'"):
        audit("basket_lift", episodes=1, cues=(Cue("arx", "nothing", ("kinova",)),))
    with pytest.raises(ChorusError, match="neither a robot nor a body"):
        audit("basket_lift", episodes=1, cues=(Cue("arx", "kinova_holds", ("sofa",)),))
    with pytest.raises(ChorusError, match="no robot"):
        audit("basket_lift", episodes=1, cues=(Cue("yam", "kinova_holds", ("kinova",)),))
    with pytest.raises(ChorusError, match="whole number"):
        audit("basket_lift", episodes=1, image_size=60, patch=16)


@pytest.mark.parametrize("task", sorted(list_tasks()))
def test_every_cue_happens_and_shows_in_the_waiting_robots_cameras(task: str) -> None:
    """Each declared cue holds while the demonstrators succeed (else it is a declaration bug), and at the
    policy's 64 px and 16 px patches it changes at least MIN_PATCHES patches of one of the waiting robot's
    own cameras, its own motion excluded, in every one of three scripted scenes."""
    assert get_task(task).cues, f"{task} declares no cues"
    results = audit(task, episodes=3, seed=0)
    assert [r.cue for r in results[: len(get_task(task).cues)]] == list(get_task(task).cues)
    for r in results:
        assert r.t is not None, f"{r.cue.label} never happened (seed {r.seed})"
        assert 0 < r.t < get_task(task).horizon_s
        seen = {c.camera: c.patches for c in r.cameras}
        assert r.passed, f"{r.cue.label} (seed {r.seed}): patches changed per camera {seen}, need {MIN_PATCHES}"


def test_the_command_prints_the_table_and_writes_pictures_and_json(tmp_path, capsys) -> None:
    assert main(["sim", "cues", "basket_lift", "--episodes", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "arx waits for kinova_holds" in out and "16 px patches" in out
    data = json.loads((tmp_path / "basket_lift_cues.json").read_text())
    assert [c["cue"] for c in data["cues"]] == [c.label for c in get_task("basket_lift").cues]
    assert data["cues"][0]["cue"] == "arx waits for kinova_holds" and all(c["passed"] == 1 for c in data["cues"])
    assert set(data["cues"][0]["cameras"]) == {"top", "wrist"}
    png = tmp_path / "basket_lift_arx_kinova_holds.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5_000
    assert main(["sim", "cues", "basket_lift", "--episodes", "0"]) == 2


def test_summary_counts_passes_per_cue() -> None:
    from chorus.sim.cues import CameraChange, CueResult

    cue = Cue("a", "e", ("b",))
    z = np.zeros((4, 4, 3), np.uint8)
    cam = lambda n: CameraChange("top", n * 10, n, n * 10, z, z, np.zeros((4, 4), bool), np.zeros((1, 1), bool))  # noqa: E731
    rows = summarize([CueResult(cue, 0, 1.0, [cam(3)]), CueResult(cue, 1, 2.0, [cam(1)]), CueResult(cue, 2, None, [])])
    (row,) = rows
    assert (row["episodes"], row["happened"], row["passed"]) == (3, 2, 1)
    assert row["cameras"]["top"]["patches"] == {"median": 2.0, "min": 1, "max": 3}
