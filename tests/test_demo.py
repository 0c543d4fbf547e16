"""`make demo`: demonstrations -> LoRA finetune -> server -> decentralized rollouts -> table, video, report."""

from __future__ import annotations

import json

import pytest

from chorus.data.video import decode_all
from chorus.demo import MARKER, DemoSettings, run_demo
from chorus.errors import ChorusError
from chorus.runtime.settings import EvalSettings


def test_demo_runs_every_stage_and_reports(tmp_path) -> None:
    out = tmp_path / "demo"
    ev = EvalSettings(episodes=1, execution_s=2.0)
    summary = run_demo(DemoSettings(out, episodes=2, steps=2, workers=1, eval=ev))
    assert set(summary["timings_s"]) == {
        "pretrained base",
        "scripted demonstrations of basket_lift",
        "LoRA finetuning",
        "serving + decentralized rollouts",
    }
    assert summary["collected"]["kept"] == 2 and len(summary["scores"]) == 1
    assert set(summary["val"]) == {"arx", "kinova"}  # per-robot validation on held-out episodes
    results = json.loads((out / "results.json").read_text())
    assert results["episodes"][0]["seed"] == 1000  # unseen scene
    robots = results["episodes"][0]["robots"]
    assert set(robots) == {"arx", "kinova"} and all(r["errors"] == 0 for r in robots.values())
    # 2 s of every chunk executed over the 22 s episode: a new chunk every 2 s (the task's 3 s: about 8)
    assert all(r["requests"] >= 10 for r in robots.values()), robots
    assert len(decode_all(out / "rollout.mp4")) > 100  # 22 s at 10 Hz
    report = (out / "report.md").read_text()
    assert "decentralized" in report.lower() and "| 1000 |" in report and "total" in report
    assert "first 2 s of every chunk" in report and "noise scale 0" in report and "dead band 0.5" in report
    # its own output is replaced on a rerun, any other directory is refused
    (out / MARKER).unlink()
    with pytest.raises(ChorusError, match="not written by `chorus demo`"):
        run_demo(DemoSettings(out, episodes=1, steps=1, workers=1, eval=EvalSettings(episodes=1)))


def test_demo_refuses_bad_settings(tmp_path) -> None:
    with pytest.raises(ChorusError, match="--steps must be at least 1"):
        run_demo(DemoSettings(tmp_path / "d", steps=0))
    with pytest.raises(ChorusError, match="--execution-s must be > 0"):
        run_demo(DemoSettings(tmp_path / "d", eval=EvalSettings(execution_s=0.0)))
    with pytest.raises(ChorusError, match="not a complete checkpoint"):
        (tmp_path / "half").mkdir()
        run_demo(DemoSettings(tmp_path / "d2", base=tmp_path / "half"))
