"""The experiment harness: cells cached as they finish, reruns reuse them, reports in the paper's layout."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from chorus.cli import main
from chorus.experiments.harness import HarnessSettings, budget_tag, cell_path, run_experiment, video_path
from chorus.experiments.methods import Budget
from chorus.experiments.table1 import measure


@pytest.mark.timeout(1200)
def test_q2_trains_once_caches_cells_and_reports(tmp_path: Path, capsys, monkeypatch) -> None:
    from chorus.experiments import harness

    s = HarnessSettings(tmp_path / "reports", tmp_path / "work", seeds=1, rollouts=1, budget=Budget(steps=2), demos=2)
    report = run_experiment("q2", s)
    for method in ("chorus", "wo_ws"):
        for side in ("left", "right"):
            cell = json.loads(cell_path(s, "handover", method, 0, f"perturb_{side}").read_text())
            assert len(cell["scores"]) == 1 and cell["protocol"]["scripted"] == ["yam"]
            ep = cell["episodes"][0]
            assert set(ep["robots"]) == {"kinova"}  # only the Kinova runs the policy; the YAM is scripted
            assert ep["robots"]["kinova"]["requests"] > 0 and ep["robots"]["kinova"]["errors"] == 0

    def models(method: str) -> dict[str, str]:
        tag = budget_tag(s, "handover", method)  # steps2-demos2-rev<R>
        return json.loads((s.work / f"models/handover/{method}/{tag}/seed0/models.json").read_text())["robots"]

    per_robot, shared = models("wo_ws"), models("chorus")
    assert per_robot["yam"] != per_robot["kinova"]  # one policy per robot without weight sharing
    assert shared["yam"] == shared["kinova"]
    text = report.read_text()
    assert "| Left perturb |" in text and "8/10" in text and "3/10" in text  # ours beside the paper's
    assert (report.parent / "q2.png").is_file()
    video = video_path(s, "handover", "chorus", "perturb_left")
    assert video.is_file() and "steps2-demos2" in video.name and f"../videos/{video.name})" in text
    # A rerun finds every cell cached: nothing is trained or evaluated again.
    stamp = {p: p.stat().st_mtime_ns for p in (s.reports / "cache").rglob("*.json")}
    capsys.readouterr()
    stray = s.reports / "videos" / "handover_chorus_standard.mp4"  # another model's, e.g. an older budget
    stray.write_bytes(b"")
    run_experiment("q2", s)
    assert "cached: handover / chorus / seed 0" in capsys.readouterr().out
    assert stray.name not in report.read_text() and video.name in report.read_text()
    assert {p: p.stat().st_mtime_ns for p in (s.reports / "cache").rglob("*.json")} == stamp
    # Another budget is another cell: never answered from this one's cache.
    more = HarnessSettings(s.reports, s.work, seeds=1, rollouts=1, budget=Budget(steps=3), demos=2)
    cell = ("handover", "chorus", 0, "perturb_left")
    assert cell_path(more, *cell) != cell_path(s, *cell)
    # A new way of evaluating re-evaluates the cached models (new cells and videos), it does not retrain.
    trained = {p: p.stat().st_mtime_ns for p in (s.work / "models").rglob("models.json")}
    monkeypatch.setattr(harness, "EVAL_VERSION", harness.EVAL_VERSION + 1)
    new = cell_path(s, *cell)
    assert f"-eval{harness.EVAL_VERSION}" in new.as_posix() and not new.exists()
    run_experiment("q2", s)
    assert new.is_file() and json.loads(new.read_text())["scores"]
    assert {p: p.stat().st_mtime_ns for p in (s.work / "models").rglob("models.json")} == trained
    assert f"-eval{harness.EVAL_VERSION}_perturb_left.mp4" in report.read_text()
    # A gripper dead band and a sampling noise scale are evaluations of their own: new cells, the same
    # models, every episode run with the band and every server sampling with the scale.
    from chorus.runtime import evaluate as runtime_evaluate

    seen: list[float] = []
    scales: list[float] = []
    real, real_serve = runtime_evaluate.evaluate, runtime_evaluate.serve_checkpoints

    def spy(task, connect, settings, **kw):
        seen.append(settings.gripper_open_below)
        return real(task, connect, settings, **kw)

    def spy_serve(checkpoints, **kw):
        scales.append(kw.get("noise_scale", 1.0))
        return real_serve(checkpoints, **kw)

    monkeypatch.setattr(runtime_evaluate, "evaluate", spy)
    monkeypatch.setattr(runtime_evaluate, "serve_checkpoints", spy_serve)
    banded = dataclasses.replace(s, gripper_open_below=0.5, noise_scale=0.0, methods=("chorus",))
    assert cell_path(banded, *cell).as_posix() == new.as_posix().replace(
        f"-eval{harness.EVAL_VERSION}/", f"-eval{harness.EVAL_VERSION}-open0.5-noise0/"
    )
    run_experiment("q2", banded)
    assert seen and set(seen) == {0.5} and cell_path(banded, *cell).is_file()
    assert scales and set(scales) == {0.0}
    assert {p: p.stat().st_mtime_ns for p in (s.work / "models").rglob("models.json")} == trained
    text = report.read_text()
    assert "--gripper-open-below 0.5 --noise-scale 0" in text and "fully open" in text and "scaled by 0" in text


def test_table1_grows_context_for_centralized_and_parameters_without_sharing() -> None:
    rows = {r["robots"]: r for r in measure((2, 3))}
    for n, r in rows.items():
        p = r["params"]["pi05"]
        assert p["wo_ws"] == n * p["chorus"] and p["centralized"] == p["chorus"]
        assert 3.0e9 < p["chorus"] < 3.6e9  # π0.5: ~3 B as the paper says
    c2, c3 = rows[2]["context"]["pi05"], rows[3]["context"]["pi05"]
    assert c3["centralized"] > c2["centralized"] > 1.8 * c2["decentralized_max"]
    assert abs(c3["decentralized_max"] - c2["decentralized_max"]) < 0.05 * c2["decentralized_max"]  # ~C for any N


def test_cli_refuses_unknown_experiments(capsys) -> None:
    assert main(["experiment", "q5"]) == 2
    assert "unknown experiment 'q5'" in capsys.readouterr().err
    # the filter reaches the harness, which names the choices
    assert main(["experiment", "q3", "--methods", "centralized", "--reports", "/nonexistent/r"]) == 2
    assert "q3 has no method ['centralized']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["experiment"])


@pytest.mark.timeout(1200)
def test_diffusion_baseline_trains_per_robot_and_runs_decentralized(tmp_path: Path) -> None:
    from chorus.experiments.harness import Protocol, ensure_models, evaluate_cell

    s = HarnessSettings(tmp_path / "reports", tmp_path / "work", rollouts=1, budget=Budget(diffusion_steps=2), demos=2)
    models = ensure_models(s, "basket_lift", "diffusion", 0)
    assert set(models["robots"]) == {"arx", "kinova"} and models["robots"]["arx"] != models["robots"]["kinova"]
    assert "steps2-demos2" in cell_path(s, "basket_lift", "diffusion", 0, "standard").as_posix()
    cell = evaluate_cell(s, "basket_lift", "diffusion", 0, Protocol("standard", 1), models)
    for name, r in cell["episodes"][0]["robots"].items():
        assert r["requests"] > 0 and r["errors"] == 0, (name, r)  # each robot sent its 2-frame history


def test_task_and_method_filters_are_checked(tmp_path: Path) -> None:
    from chorus.errors import ChorusError

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", tasks=("basket_lift",), methods=("centralized",))
    with pytest.raises(ChorusError, match=r"q3 has no method \['centralized'\].*centralized_down"):
        run_experiment("q3", s)
    s = HarnessSettings(tmp_path / "r", tmp_path / "w", tasks=("three_robot_transport",))
    with pytest.raises(ChorusError, match="q1 has no task"):
        run_experiment("q1", s)


def test_a_changed_demonstrator_never_reuses_cached_demos_models_or_cells(tmp_path: Path, monkeypatch) -> None:
    from chorus.experiments.harness import demos_tag
    from chorus.sim.tasks.handover import Handover
    from chorus.sim.tasks.three_robot_transport import ThreeRobotTransport

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    assert demos_tag(s, "three_robot_transport") == "demos2-rev3"  # cameras moved, then the start and grasps
    monkeypatch.setattr(ThreeRobotTransport, "revision", 1)
    assert demos_tag(s, "three_robot_transport") == "demos2"  # revision 1: the tags cells were first cached under
    before = cell_path(s, "handover", "chorus", 0, "standard")
    assert demos_tag(s, "handover") == "demos2-rev9"  # its task changed eight times
    monkeypatch.setattr(Handover, "revision", 10)
    after = cell_path(s, "handover", "chorus", 0, "standard")
    assert before != after and "steps1200-demos2-rev10" in after.as_posix()
    assert demos_tag(s, "basket_lift") == "demos2-rev4"


def test_another_normalisation_floor_is_another_model_and_cell(tmp_path: Path, monkeypatch) -> None:
    import dataclasses

    from chorus.training import presets

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    before = budget_tag(s, "handover", "chorus")
    assert "floor" not in before  # the presets are at π0.5's default
    cfg, text = presets._PRESETS["handover"]
    floored = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, min_spread=0.01))
    monkeypatch.setitem(presets._PRESETS, "handover", (floored, text))
    assert budget_tag(s, "handover", "chorus") == before + "-floor0.01"
    assert budget_tag(s, "handover", "diffusion").endswith("-floor0.01")  # diffusion trains with it too
    assert "floor" not in budget_tag(s, "basket_lift", "chorus")
