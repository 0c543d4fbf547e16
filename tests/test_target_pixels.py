"""scripts/target_pixels.py: the pixels of a grasp target and of its object in a robot's own cameras."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "target_pixels.py"


def load():
    spec = importlib.util.spec_from_file_location("target_pixels", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_count_takes_only_the_geom_asked_for_and_the_patches_it_touches() -> None:
    geom = int(mujoco.mjtObj.mjOBJ_GEOM)
    seg = np.zeros((32, 32, 2), np.int32)
    seg[..., 0], seg[..., 1] = -1, -1
    seg[0:2, 0:3] = (7, geom)  # 6 px in the first 16 px patch
    seg[20, 20] = (7, geom)  # 1 px in the last one
    seg[5, 5] = (7, int(mujoco.mjtObj.mjOBJ_SITE))  # id 7 of another kind of object: not the geom
    seg[10, 10] = (8, geom)
    assert load().count(seg, 7, 16) == (7, 2)


def test_the_tape_kinova_sees_its_tab_as_a_few_pixels_beside_the_case(monkeypatch, capsys) -> None:
    """One scripted tape episode: a row at the cue and at the close per camera, then its score; the tab, a
    small dark part, shows in the top view in fewer pixels than the case it sticks out of."""
    argv = ["target_pixels.py", "tape_measure", "kinova", "case_held_up", "tape_tab", "tape_case", "--episodes", "1"]
    monkeypatch.setattr(sys, "argv", argv)
    load().main()
    *rows, score = [ln.split() for ln in capsys.readouterr().out.splitlines()[1:]]
    assert [(r[1], r[3]) for r in rows] == [("cue", "top"), ("cue", "wrist"), ("close", "top"), ("close", "wrist")]
    assert score == ["0", "scripted", "score", "1.0"]  # the scripted Kinova pulls the tape out
    cue_top = rows[0]
    tab, case = int(cue_top[4]), int(cue_top[6])
    assert 0 < tab < case and float(rows[0][2]) < float(rows[2][2])  # the close after the cue


def test_user_mistakes_are_refused_without_a_traceback(monkeypatch, capsys) -> None:
    mod = load()
    for args, says in (
        (["tape_measure", "kinova", "case_held_up", "tape_tab", "nope"], "has no geom named nope"),
        (["tape_measure", "kinova", "nope", "tape_tab", "tape_case"], "has no cue 'nope'"),
        (["handover", "kinova", "book_presented", "book", "book", "--tab-half", "0.03", "0.01", "0.01"], "--tab-half"),
        (
            ["tape_measure", "kinova", "case_held_up", "tape_tab", "tape_case", "--tab-half", "0.03", "0", "0.01"],
            "positive",
        ),
    ):
        monkeypatch.setattr(sys, "argv", ["target_pixels.py", *args, "--episodes", "1"])
        with pytest.raises(SystemExit) as exit_:
            mod.main()
        assert exit_.value.code == 2
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err
