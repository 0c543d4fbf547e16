"""The evaluation layer: the protocol's statistics and goals on constructed outcomes, cells keyed by
everything that determines them, the harness caching cells as they finish and reports regenerated
from them, the methods served and deployed without the runner naming one."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from chorus.cli import main
from chorus.eval import protocol
from chorus.eval.harness import Cell, HarnessSettings, ensure_models, evaluate_cell, fill_cells, prune, read_cell
from chorus.eval.methods import Budget, get_method
from chorus.eval.protocol import Ahead, AtLeast, Outcome, SameBudget, Variant, digest, get_experiment
from chorus.eval.report import write_index, write_report
from chorus.eval.stats import mcnemar_p, paired_bootstrap, wilson
from chorus.eval.table1 import measure
from chorus.runtime.settings import EvalSettings

TINY = EvalSettings(episodes=1)


# ------------------------------------------------------------------------------------------ statistics
def test_wilson_intervals_are_honest_at_the_edges() -> None:
    assert wilson(0, 10)[0] == 0.0 and abs(wilson(0, 10)[1] - 0.2775) < 1e-3  # 0/10 is not "0 ± 0"
    assert abs(wilson(10, 10)[0] - 0.7225) < 1e-3 and wilson(10, 10)[1] == pytest.approx(1.0)
    lo, hi = wilson(15, 30)
    assert lo < 0.5 < hi and abs((lo + hi) / 2 - 0.5) < 1e-9
    assert all(math.isnan(x) for x in wilson(0, 0))  # no rollouts, no interval
    for n in range(1, 121):  # the rate lies inside its own interval, the edges included, at every size
        for k in range(n + 1):
            lo, hi = wilson(k, n)
            assert lo <= k / n <= hi, (k, n, lo, hi)
        assert wilson(0, n)[0] == 0.0 and wilson(n, n)[1] == 1.0


def test_mcnemar_and_the_paired_bootstrap() -> None:
    assert mcnemar_p(0, 0) == 1.0 and mcnemar_p(5, 5) == 1.0
    assert mcnemar_p(10, 0) < 0.002 < mcnemar_p(7, 1) < 0.08  # exact binomial tails
    assert mcnemar_p(3, 9) == mcnemar_p(9, 3)
    a, b = [1.0] * 20 + [0.0] * 10, [1.0] * 10 + [0.0] * 20
    d, lo, hi = paired_bootstrap(a, b)
    assert d == pytest.approx(1 / 3) and lo < d < hi and lo > 0


def _outcomes(table: dict[tuple[str, str, str], list[float]]):
    """(task, method, variant) -> scores over seeds 0/1 and scenes 1000.., for constructed goals."""

    def get(task: str, method: str, variant: str) -> list[Outcome]:
        scores = table.get((task, method, variant), [])
        half = len(scores) // 2
        return [Outcome(i // half if half else 0, 1000 + i % max(half, 1), s) for i, s in enumerate(scores)]

    return get


def test_goals_on_constructed_outcomes() -> None:
    label = str
    strong, weak = [1.0] * 24 + [0.0] * 6, [1.0] * 6 + [0.5] * 6 + [0.0] * 18  # 80 % and 20 % full success
    out = _outcomes({("t", "chorus", "standard"): strong, ("t", "diffusion", "standard"): weak})
    g = AtLeast("chorus", "t", 0.7).evaluate(out, label)
    assert g.met and g.measured == pytest.approx(0.8) and g.low < 0.8 < g.high and g.detail == "24/30"
    assert not AtLeast("diffusion", "t", 0.7).evaluate(out, label).met  # half credit is not success
    ahead = Ahead("chorus", "diffusion", ("t",), 0.40).evaluate(out, label)
    assert ahead.met and ahead.measured == pytest.approx(0.6) and "McNemar p" in ahead.detail
    assert not Ahead("diffusion", "chorus", ("t",), 0.0).evaluate(out, label).met
    assert Ahead("chorus", "chorus", ("t",), 0.0, significant=False).evaluate(out, label).met  # ties pass "≥"
    zeros = _outcomes({("t", "a", "standard"): [0.0] * 10, ("t", "b", "standard"): [0.0] * 10})
    assert not Ahead("a", "b", ("t",), 0.0, significant=False).evaluate(zeros, label).met  # 0 vs 0 is no evidence
    # variants that share scene seeds are paired within each variant, not merged
    two = _outcomes({("t", "a", "left"): [1.0] * 10, ("t", "a", "right"): [0.0] * 10,
                     ("t", "b", "left"): [0.0] * 10, ("t", "b", "right"): [0.0] * 10})  # fmt: skip
    both = Ahead("a", "b", ("t",), 0.0, ("left", "right"), significant=False).evaluate(two, label)
    assert both.measured == pytest.approx(0.5) and "paired over 20 rollouts" in both.detail
    missing = AtLeast("chorus", "other", 0.7).evaluate(out, label)
    assert missing.met is None and missing.to_json()["met"] is None  # not evaluated is not "failed"
    assert json.loads(json.dumps(missing.to_json(), allow_nan=False))["measured"] is None  # strict JSON: null
    # a mean over some of a goal's tasks is shown but decides nothing yet
    part = Ahead("chorus", "diffusion", ("t", "other"), 0.40).evaluate(out, label)
    assert part.met is None and part.measured == pytest.approx(0.6) and part.detail.startswith("so far t only")


def test_the_same_budget_goal_compares_training_time_per_seed() -> None:
    times = {("t", "diffusion"): {0: 500.0, 1: 560.0}, ("t", "chorus"): {0: 520.0, 1: 540.0},
             ("u", "diffusion"): {0: 900.0}, ("u", "chorus"): {0: 500.0}}  # fmt: skip

    def train_s(task: str, method: str) -> dict[int, float]:
        return times.get((task, method), {})

    g = SameBudget("diffusion", "chorus", ("t",)).evaluate_cost(train_s, str)
    assert g.met and g.measured == pytest.approx(1060 / 1060) and g.low == pytest.approx(500 / 520)
    assert g.high == pytest.approx(560 / 540)
    off = SameBudget("diffusion", "chorus", ("t", "u")).evaluate_cost(train_s, str)
    assert off.met is False and off.high == pytest.approx(1.8)  # one seed at 1.8x fails the goal
    part = SameBudget("diffusion", "chorus", ("t", "v")).evaluate_cost(train_s, str)
    assert part.met is None and part.detail.startswith("so far t only")
    assert SameBudget("diffusion", "chorus", ("v",)).evaluate_cost(train_s, str).met is None


# ---------------------------------------------------------------------------------------------- keys
def test_a_cell_is_keyed_by_everything_that_determines_it(tmp_path: Path, monkeypatch) -> None:
    from chorus.sim.tasks.handover import Handover
    from chorus.training import presets

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    cell = Cell("handover", "chorus", 0, Variant("standard"))
    base = cell.path(s, EvalSettings())
    assert base.parent == tmp_path / "r/cache/handover/chorus" and base.stem == digest(cell.key(s, EvalSettings()))
    changed = {
        "budget": cell.path(dataclasses.replace(s, budget=Budget(steps=3)), EvalSettings()),
        "demos": cell.path(dataclasses.replace(s, demos=3), EvalSettings()),
        "seed": Cell("handover", "chorus", 1, Variant("standard")).path(s, EvalSettings()),
        "settings": cell.path(s, EvalSettings(episodes=10)),
        "latency": cell.path(s, EvalSettings(latency=dataclasses.replace(EvalSettings().latency, jitter_ms=5.0))),
        "ablation": Cell("handover", "chorus", 0, Variant("standard"), protocol.ABLATIONS[0]).path(s, EvalSettings()),
    }
    monkeypatch.setattr(Handover, "revision", Handover.revision + 1)
    changed["revision"] = cell.path(s, EvalSettings())
    monkeypatch.undo()
    monkeypatch.setattr(protocol, "EVAL_VERSION", protocol.EVAL_VERSION + 1)
    changed["eval version"] = cell.path(s, EvalSettings())
    monkeypatch.undo()
    cfg, text = presets._PRESETS["handover"]
    floored = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, min_spread=0.01))
    monkeypatch.setitem(presets._PRESETS, "handover", (floored, text))
    changed["normalisation floor"] = cell.path(s, EvalSettings())
    monkeypatch.undo()
    for what, p in changed.items():
        assert p != base, what
    assert len(set(changed.values())) == len(changed)
    assert cell.path(s, EvalSettings()) == base  # and nothing else moves it
    ablated = Cell("handover", "chorus", 0, Variant("standard"), protocol.ABLATIONS[0])
    assert ablated.path(s, EvalSettings()) == cell.path(s, EvalSettings(noise_scale=1.0))  # the same evaluation


def test_the_read_out_weight_keys_only_the_methods_that_train_with_it(tmp_path: Path) -> None:
    from chorus.eval.methods import METHODS

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    heavier = dataclasses.replace(s, budget=Budget(look_weight=0.5))
    without = dataclasses.replace(s, budget=Budget(look_weight=0.0))
    for method in ("chorus", "wo_ws", "centralized_down", "centralized_up"):
        cell = Cell("basket_lift", method, 0, Variant("standard"))
        assert len({cell.path(x, EvalSettings()) for x in (s, heavier, without)}) == 3
        assert "look_weight" not in METHODS[method].settings(without.budget)  # as keyed before the read-out
    for method in ("no_images", "diffusion"):
        cell = Cell("basket_lift", method, 0, Variant("standard"))
        assert cell.path(s, EvalSettings()) == cell.path(heavier, EvalSettings()), method


def test_a_base_with_other_weights_keys_its_models_apart(tmp_path: Path) -> None:
    import shutil

    from chorus.eval.methods import METHODS

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    cell = Cell("basket_lift", "chorus", 0, Variant("standard"))
    assert "base_weights" not in METHODS["chorus"].settings(s.budget)  # the committed base: keys as before
    copy = tmp_path / "assets/pi05_tiny_base"
    shutil.copytree(s.budget.base, copy)
    same = dataclasses.replace(s, budget=Budget(base=str(copy)))
    assert "base_weights" not in METHODS["chorus"].settings(same.budget)
    weights = copy / "model/model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # pretrained again, in place
    other = METHODS["chorus"].settings(same.budget)
    assert other["base"] == str(copy) and len(other["base_weights"]) == 16
    assert cell.path(same, EvalSettings()) != cell.path(s, EvalSettings())
    assert "base_weights" not in METHODS["diffusion"].settings(same.budget)  # trained from scratch


def test_each_method_trains_with_the_read_out_weight_its_key_records(tmp_path: Path, monkeypatch) -> None:
    from chorus.eval import harness
    from chorus.eval.methods import METHODS

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2, budget=Budget(look_weight=0.3))
    monkeypatch.setattr(harness, "ensure_data", lambda s, task, demonstrators=None: tmp_path / "data")
    seen = {}
    for name in ("chorus", "no_images", "centralized_down", "diffusion"):

        def train(task, data, out, seed, budget, name=name):
            seen[name] = budget.look_weight
            return {"r": "ckpt"}

        monkeypatch.setitem(METHODS, name, dataclasses.replace(METHODS[name], train=train))
        info = harness.ensure_models(s, "basket_lift", name, 0)
        assert info["key"]["method_settings"].get("look_weight", 0.0) == seen[name]
    assert seen == {"chorus": 0.3, "no_images": 0.0, "centralized_down": 0.3, "diffusion": 0.0}


def test_a_trial_of_another_base_trains_from_it_whatever_the_harness_base(tmp_path: Path, monkeypatch) -> None:
    """chorus_find finetunes its own base (committed), keys its models by that base's path and weights, and
    the harness's --base moves CHORUS but not it."""
    from chorus.eval import harness
    from chorus.eval.methods import FIND_BASE, METHODS, weights_digest

    monkeypatch.setattr(harness, "ensure_data", lambda s, task, demonstrators=None: tmp_path / "data")
    seen: dict[tuple[str, str], str] = {}
    for base in ("assets/pi05_tiny_base", str(tmp_path / "elsewhere")):
        s = HarnessSettings(tmp_path / "r", tmp_path / base.replace("/", "_"), demos=2, budget=Budget(base=base))
        keys = {}
        for name in ("chorus", "chorus_find", "chorus_find_eq", "chorus_eq"):

            def train(task, data, out, seed, budget, name=name, base=base):
                seen[name, base] = budget.base
                return {"r": "ckpt"}

            monkeypatch.setitem(METHODS, name, dataclasses.replace(METHODS[name], train=train))
            key = keys[name] = harness.ensure_models(s, "basket_lift", name, 0)["key"]["method_settings"]
            assert key["base"] == seen[name, base]
            if name.startswith("chorus_find"):
                assert key["base_weights"] == weights_digest(FIND_BASE) != weights_digest("assets/pi05_tiny_base")
        # the finding base with w/o WS's exposure keys as both of its parents' changes, and as neither parent
        both = keys["chorus_find_eq"]
        assert (both["weighting"], both["steps_per"]) == ("balanced", "robot")
        assert both == {**keys["chorus_eq"], "base": FIND_BASE, "base_weights": both["base_weights"]}
        assert both != keys["chorus_find"] and both != keys["chorus_eq"]
    assert seen["chorus", str(tmp_path / "elsewhere")] == str(tmp_path / "elsewhere")
    for name in ("chorus_find", "chorus_find_eq"):
        assert seen[name, "assets/pi05_tiny_base"] == seen[name, str(tmp_path / "elsewhere")] == FIND_BASE
    # q1 runs the exposure trial where the Kinova has a third of the tuples, and not on basket_lift
    q1 = get_experiment("q1")
    assert [t for t in q1.tasks if q1.runs(t, "chorus_find_eq")] == ["tape_measure", "handover"]
    assert all(q1.runs(t, "chorus_find") for t in q1.tasks)
    # the committed base is a real one of its registered architecture, so a finetune takes its config
    from chorus.training.presets import shortened_finetune

    cfg = shortened_finetune("basket_lift", data="d", runs_dir=tmp_path, exp_name="x", steps=10, init=FIND_BASE)
    assert cfg.model == "pi05_tiny_stem"
    # the report's set-up names the base of each method that has its own, and of none that has not
    from chorus.eval.report import write_report

    def setup_line(exp: str) -> str:
        text = write_report(get_experiment(exp), HarnessSettings(tmp_path / exp, tmp_path / "w"), EvalSettings())
        return next(line for line in text.read_text().splitlines() if line.startswith("- training:"))

    assert f"(CHORUS (finding base) on `{FIND_BASE}`)" in setup_line("q4")
    six = (
        "CHORUS (finding base), CHORUS (finding base, w/o WS's exposure), CHORUS (w/o WS, finding base), "
        "CHORUS (finding base, w/o WS's exposure, wandering wrists), "
        "CHORUS (finding base, w/o WS's exposure, wandering wrists, floor 0.01), "
        "CHORUS (finding base, w/o WS's exposure, wandering wrists, floor 0.01, retries)"
    )
    seven = six + ", CHORUS (w/o WS, finding base, wandering wrists, floor 0.01, retries)"  # its Q2 pair
    for exp, methods in (("q1", six), ("q2", seven)):  # one base, named once for the methods that finetune it
        line = setup_line(exp)
        assert line.count(FIND_BASE) == 1 and f"({methods} on `{FIND_BASE}`)" in line, exp
    assert "finding base" not in setup_line("q3") and "`assets/pi05_tiny_base`" in setup_line("q3")
    # and which methods train their steps per robot (w/o WS's exposure), so a reader counts their compute
    per_robot = [get_method(m).label for m in get_experiment("q1").methods if get_method(m).steps_per == "robot"]
    assert "CHORUS (finding base, w/o WS's exposure)" in per_robot and "CHORUS" not in per_robot
    assert f"({', '.join(per_robot)}: 1200 per robot, times the team's size)" in setup_line("q1")
    assert "per robot, times" not in setup_line("q3")


# ------------------------------------------------------------------------------------------- harness
@pytest.mark.timeout(1200)
def test_q2_trains_once_caches_cells_and_reports_under_the_protocol(tmp_path: Path, capsys, monkeypatch) -> None:
    s = HarnessSettings(tmp_path / "reports", tmp_path / "work", seeds=1, budget=Budget(steps=2), demos=2)
    exp = get_experiment("q2")
    assert fill_cells(exp, s, TINY) == 32  # 16 methods x 2 sides x 1 seed
    for method in exp.methods:
        for variant, side in zip(exp.variants, ("left", "right"), strict=True):
            cell = read_cell(s, TINY, Cell("handover", method, 0, variant))
            assert cell is not None and len(cell["scores"]) == 1
            assert cell["key"]["settings"]["scripted"] == ["yam"] and cell["key"]["settings"]["perturb"] == side
            ep = cell["episodes"][0]
            assert set(ep["robots"]) == {"kinova"}  # only the Kinova runs the policy; the YAM is scripted
            assert ep["robots"]["kinova"]["requests"] > 0 and ep["robots"]["kinova"]["errors"] == 0

    def models(method: str) -> dict[str, str]:
        return ensure_models(s, "handover", method, 0)["robots"]  # cached: not trained again

    per_robot, shared = models("wo_ws"), models("chorus")
    assert per_robot["yam"] != per_robot["kinova"]  # one policy per robot without weight sharing
    assert shared["yam"] == shared["kinova"]
    # The reach-noise trial trains the same recipes on its own, noisy demonstrations.
    trial = ensure_models(s, "handover", "chorus_rn", 0)
    assert Path(trial["data"]).name.endswith("-noise0.015")
    assert "-noise" not in ensure_models(s, "handover", "chorus", 0)["data"]
    assert trial["robots"]["yam"] == trial["robots"]["kinova"] != shared["yam"]
    assert models("wo_ws_rn")["yam"] != models("wo_ws_rn")["kinova"]
    eq = ensure_models(s, "handover", "chorus_rn_eq", 0)
    assert eq["data"] == trial["data"] and eq["robots"]["yam"] == eq["robots"]["kinova"] != trial["robots"]["yam"]
    eq_canonical = ensure_models(s, "handover", "chorus_eq", 0)  # the same exposure on the canonical data
    assert eq_canonical["data"] == ensure_models(s, "handover", "chorus", 0)["data"]
    assert eq_canonical["robots"]["yam"] == eq_canonical["robots"]["kinova"] not in (shared["yam"], eq["robots"]["yam"])
    # the finding-base pair: shared with w/o WS's exposure, and one policy per robot, both from the find base
    find_eq, find_wo = models("chorus_find_eq"), models("wo_ws_find")
    assert find_eq["yam"] == find_eq["kinova"] != eq_canonical["robots"]["yam"]
    assert find_wo["yam"] != find_wo["kinova"] and find_wo["yam"] != per_robot["yam"]
    # ... and the shared one again on demonstrations whose wrists wander, collected apart
    wander = ensure_models(s, "handover", "chorus_find_eq_ww", 0)
    assert Path(wander["data"]).name.endswith("-wander0.02") and wander["data"] != trial["data"]
    assert wander["robots"]["yam"] == wander["robots"]["kinova"] != find_eq["yam"]
    floored = ensure_models(s, "handover", "chorus_find_eq_wwf", 0)  # the same data, its own floor
    assert floored["data"] == wander["data"] and floored["robots"]["yam"] not in (wander["robots"]["yam"],)
    retried = ensure_models(s, "handover", "chorus_find_eq_wwfr", 0)  # its own data: the Kinova retries
    assert Path(retried["data"]).name.endswith("-wander0.02-retry0.4") and retried["data"] != wander["data"]
    assert retried["robots"]["yam"] == retried["robots"]["kinova"] != floored["robots"]["yam"]
    unshared = models("wo_ws_find_wwfr")  # its pair: the same data, one policy per robot
    assert ensure_models(s, "handover", "wo_ws_find_wwfr", 0)["data"] == retried["data"]
    assert unshared["yam"] != unshared["kinova"] and retried["robots"]["yam"] not in unshared.values()
    canonical_on_them = ensure_models(s, "handover", "chorus_wwfr", 0)  # the same data, CHORUS's own recipe
    assert canonical_on_them["data"] == retried["data"]
    assert canonical_on_them["robots"]["yam"] == canonical_on_them["robots"]["kinova"] != retried["robots"]["yam"]
    report = write_report(exp, s, TINY)
    text = report.read_text()
    assert text.index("## Goals") < text.index("## Setup")  # the goals come first
    assert "| Left perturb |" in text and "8/10" in text and "3/10" in text  # ours beside the paper's
    head = next(line for line in text.splitlines() if line.startswith("| | CHORUS"))
    assert head.count("paper:") == 2 and "CHORUS (floor 0.01)" in head  # the paper has no floor trial
    assert "| handover | CHORUS (reach noise) | CHORUS (w/o WS, reach noise) | " in text  # the trial's own pairs
    assert "| handover | CHORUS (reach noise, w/o WS's exposure) | CHORUS (reach noise) | " in text
    assert "| handover | CHORUS (w/o WS's exposure) | CHORUS (w/o WS) | " in text
    assert "| handover | CHORUS | CHORUS (reach noise) | " in text
    assert "| handover | CHORUS (finding base, w/o WS's exposure) | CHORUS (w/o WS, finding base) | " in text
    assert (
        "| handover | CHORUS (finding base, w/o WS's exposure, wandering wrists) | "
        "CHORUS (finding base, w/o WS's exposure) | " in text
    )
    assert "noise scale 0" in text and "gripper dead band 0.5" in text  # the settings it ran with
    assert "(`EvalSettings`, not the library's defaults: `episodes`)" in text  # TINY is not canonical
    summary = json.loads((report.parent / "summary.json").read_text())
    assert [set(g) for g in summary] == [{"goal", "measured", "low", "high", "met"}] * 2
    assert (report.parent / "q2.png").is_file()
    videos = sorted((s.reports / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["q2_handover_chorus_seed0_perturb_left.mp4"]  # canonical only
    assert f"../videos/{videos[0].name})" in text
    index = write_index(s, TINY).read_text()
    assert "[Q2](q2/report.md)" in index and "goals met" in index and "Wilson" in index
    assert "These ran with not the library's defaults: `episodes`: 1 rollouts per cell" in index
    assert "- Q1: " in index and "not run yet (`chorus experiment q1`)" in index  # no dead links
    # A rerun finds every cell cached: nothing is trained or evaluated again.
    stamp = {p: p.stat().st_mtime_ns for p in (s.reports / "cache").rglob("*.json")}
    capsys.readouterr()
    assert fill_cells(exp, s, TINY) == 0
    assert "cached: handover / chorus / seed 0 / perturb_left" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in (s.reports / "cache").rglob("*.json")} == stamp
    # Another evaluation (standard sampling) is new cells on the same models: every server samples with it.
    from chorus.serving import server as serving_server

    scales: list[float] = []

    init = serving_server.PolicyServer.__init__

    def spy(self, policy, **kw):
        scales.append(policy.noise_scale)
        init(self, policy, **kw)

    monkeypatch.setattr(serving_server.PolicyServer, "__init__", spy)
    trained = {p: p.stat().st_mtime_ns for p in (s.work / "models").rglob("models.json")}
    noisy = dataclasses.replace(TINY, noise_scale=1.0)
    only_chorus = dataclasses.replace(s, methods=("chorus",))
    assert fill_cells(exp, only_chorus, noisy) == 2
    assert scales and set(scales) == {1.0}
    assert {p: p.stat().st_mtime_ns for p in (s.work / "models").rglob("models.json")} == trained
    # The superseded cells are pruned (for the settings asked), the ones in use kept.
    before = set((s.reports / "cache").rglob("*.json"))
    gone = prune(s, TINY)
    assert len(gone) == 2 and all("chorus" in p.parts for p in gone)
    assert set((s.reports / "cache").rglob("*.json")) == before - set(gone)


def test_the_report_counts_events_per_training_seed() -> None:
    from chorus.eval.report import Results, _outcome_lines

    exp = get_experiment("q1")

    def cell(seed: int, held: list[bool]) -> dict:
        return {"episodes": [{"outcome": {"yam_held": h, "kinova_holds": False}} for h in held]}

    res = Results.__new__(Results)  # the cells alone, as read from the cache
    res.cells = {
        Cell("handover", "chorus", 0, Variant("standard")): cell(0, [True] * 3 + [False]),
        Cell("handover", "chorus", 1, Variant("standard")): cell(1, [False] * 4),
        Cell("handover", "wo_ws", 0, Variant("standard")): cell(0, [True]),
    }
    lines = _outcome_lines(exp, res)
    assert "- handover, CHORUS: kinova_holds 0/8 (0 + 0), yam_held 3/8 (3 + 0)" in lines  # one seed does it all
    assert "- handover, CHORUS (w/o WS): kinova_holds 0/1, yam_held 1/1" in lines  # one seed: no split
    # an event that only the later cell records is counted over that cell's episodes, not as never seen
    newer = {"episodes": [{"outcome": {"yam_held": True, "kinova_grasped": g}} for g in (True, False)]}
    res.cells[Cell("handover", "chorus", 1, Variant("standard"))] = newer
    lines = _outcome_lines(exp, res)
    assert "- handover, CHORUS: kinova_grasped 1/2, kinova_holds 0/4, yam_held 5/6 (3 + 2)" in lines


def test_table1_grows_context_for_centralized_and_parameters_without_sharing() -> None:
    rows = {r["robots"]: r for r in measure((2, 3))}
    for n, r in rows.items():
        p = r["params"]["pi05"]
        assert p["wo_ws"] == n * p["chorus"] and p["centralized"] == p["chorus"]
        assert 3.0e9 < p["chorus"] < 3.6e9  # π0.5: ~3 B as the paper says
    c2, c3 = rows[2]["context"]["pi05"], rows[3]["context"]["pi05"]
    assert c3["centralized"] > c2["centralized"] > 1.8 * c2["decentralized_max"]
    assert abs(c3["decentralized_max"] - c2["decentralized_max"]) < 0.05 * c2["decentralized_max"]  # ~C for any N


def test_cli_refuses_unknown_experiments_and_bad_filters(capsys, tmp_path: Path) -> None:
    assert main(["experiment", "q5"]) == 2
    assert "unknown experiment 'q5'" in capsys.readouterr().err
    assert main(["experiment", "q3", "--methods", "centralized", "--reports", str(tmp_path / "r")]) == 2
    assert "q3 has no method ['centralized']" in capsys.readouterr().err
    assert main(["experiment", "q1", "--tasks", "three_robot_transport", "--reports", str(tmp_path / "r")]) == 2
    assert "q1 has no task" in capsys.readouterr().err
    assert main(["experiment", "q1", "--eval.episodes", "0"]) == 2
    assert "--episodes must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["experiment"])


@pytest.mark.timeout(1200)
def test_the_diffusion_baseline_trains_per_robot_and_runs_decentralized(tmp_path: Path) -> None:
    s = HarnessSettings(tmp_path / "reports", tmp_path / "work", budget=Budget(diffusion_steps=4), demos=2)
    models = ensure_models(s, "basket_lift", "diffusion", 0)
    assert set(models["robots"]) == {"arx", "kinova"} and models["robots"]["arx"] != models["robots"]["kinova"]
    for ckpt in models["robots"].values():  # the team's budget, split over its two robots
        assert json.loads((Path(ckpt) / "diffusion.json").read_text())["train"]["steps"] == 2
    assert get_method("diffusion").settings(s.budget)["steps_per"] == "team"
    assert "steps_per" not in get_method("chorus").settings(s.budget)  # the VLA methods' keys are unchanged
    cell = evaluate_cell(
        s, TINY, get_experiment("q1"), Cell("basket_lift", "diffusion", 0, Variant("standard")), models
    )
    for name, r in cell["episodes"][0]["robots"].items():
        assert r["requests"] > 0 and r["errors"] == 0, (name, r)  # each robot sent its 2-frame history
    assert get_method("diffusion").deployment.name == "decentralized"
    assert get_method("centralized_down").deployment.name == "centralized"
