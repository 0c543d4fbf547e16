"""The trial methods beside the protocol's: each keys its models by exactly its one change, collects or
trains with it, and leaves every other method's models as they were."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from chorus.eval.harness import HarnessSettings
from chorus.eval.methods import Budget, get_method
from chorus.eval.protocol import get_experiment
from chorus.runtime.settings import EvalSettings
from chorus.sim.demonstrators import Demonstrators


def test_the_exposure_trial_gives_each_robot_of_one_shared_policy_what_wo_ws_gives_its_own(
    tmp_path: Path, monkeypatch
) -> None:
    from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
    from chorus.data.synthetic import write_synthetic_team
    from chorus.data.team import TeamDataset
    from chorus.training.data import build_data

    root = write_synthetic_team(tmp_path / "team", episodes=4, seconds=1.0)  # kinova at half the yam's rate
    save_stats(root / NORM_STATS_NAME, compute_team_stats(TeamDataset(root)))
    seen = []

    def fake_run(cfg):
        seen.append(cfg)
        return tmp_path / "run"

    monkeypatch.setattr("chorus.training.trainer.train_to_completion", fake_run)
    budget = Budget(steps=10)
    shares = {}
    for name in ("chorus_rn", "chorus_rn_eq"):
        robots = get_method(name).train("handover", root, tmp_path / name, 0, budget)
        assert robots == {"kinova": str(tmp_path / "run"), "yam": str(tmp_path / "run")}  # one shared policy
        cfg = dataclasses.replace(seen[-1], look_weight=0.0)  # the synthetic team records no look target
        shares[name] = build_data(cfg, root, horizon=4).sampler.shares()
    canonical, eq = seen
    assert canonical.num_steps == 10 and eq.num_steps == 20  # the budget's steps for each of the two robots
    assert eq.optim.decay_steps == 20 and eq.save_every == 5  # the schedule follows the steps
    assert shares["chorus_rn"]["kinova"] == pytest.approx(1 / 3, abs=0.05)  # per tuple: the YAM has twice
    assert shares["chorus_rn_eq"] == {"kinova": 0.5, "yam": 0.5}
    # so the shared Kinova gets 20 x 0.5 = 10 steps' batches, as w/o WS's Kinova policy does
    settings = get_method("chorus_rn_eq").settings(budget)
    assert settings["steps"] == 10 and settings["steps_per"] == "robot" and settings["weighting"] == "balanced"
    assert "weighting" not in get_method("chorus_rn").settings(budget)  # the other keys are unchanged
    assert get_method("chorus_rn_eq").recipe == "chorus_rn_eq"  # its own models, on the reach-noise data
    # the canonical-data twin: the same exposure, the canonical demonstrations, models of its own
    eq_canonical = get_method("chorus_eq")
    assert eq_canonical.demonstrators == Demonstrators() and eq_canonical.recipe == "chorus_eq"
    assert eq_canonical.settings(budget) == settings
    balanced = get_method("chorus_bal").settings(budget)  # the weighting alone, at CHORUS's steps
    assert balanced["weighting"] == "balanced" and "steps_per" not in balanced


def test_the_floor_trial_keys_and_trains_with_its_own_normalisation_floor(tmp_path: Path, monkeypatch) -> None:
    from chorus.eval import harness
    from chorus.eval.methods import FLOOR_TRIAL, METHODS
    from chorus.training import trainer as trainer_mod

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    chorus, floor = (harness.models_key(s, "handover", m, 0) for m in ("chorus", "chorus_floor"))
    assert floor["min_spread"] == FLOOR_TRIAL != chorus["min_spread"]
    assert {k: v for k, v in floor.items() if k not in ("min_spread", "method")} == {
        k: v for k, v in chorus.items() if k not in ("min_spread", "method")
    }  # the same budget, data and seed: only the floor tells the two apart
    seen = {}

    def fake_train(cfg):
        seen[cfg.data.min_spread] = cfg.look_weight
        return tmp_path / "run"

    monkeypatch.setattr(trainer_mod, "train_to_completion", fake_train)
    monkeypatch.setattr("chorus.data.team.TeamDataset", lambda *a, **k: type("T", (), {"robot_names": ["yam"]})())
    for name in ("chorus", "chorus_floor"):
        assert METHODS[name].train("handover", tmp_path / "data", tmp_path / "out", 0, s.budget) == {
            "yam": str(tmp_path / "run")
        }
    assert seen == {chorus["min_spread"]: s.budget.look_weight, FLOOR_TRIAL: s.budget.look_weight}


def test_the_state_noise_trial_keys_and_trains_with_noise_on_the_states_only(tmp_path: Path, monkeypatch) -> None:
    from chorus.eval import harness
    from chorus.eval.methods import METHODS, STATE_NOISE_TRIAL
    from chorus.training import trainer as trainer_mod

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    chorus, noisy = (harness.models_key(s, "three_robot_transport", m, 0) for m in ("chorus", "chorus_sn"))
    assert "state_noise" not in chorus["method_settings"]  # CHORUS's cached models keep their key
    assert noisy["method_settings"].pop("state_noise") == STATE_NOISE_TRIAL > 0
    assert {k: v for k, v in noisy.items() if k != "method"} == {k: v for k, v in chorus.items() if k != "method"}
    seen = {}

    def fake_train(cfg):
        seen[cfg.data.state_noise] = (cfg.data.weighting, dict(cfg.data.robot_weights), cfg.data.min_spread)
        return tmp_path / "run"

    monkeypatch.setattr(trainer_mod, "train_to_completion", fake_train)
    monkeypatch.setattr("chorus.data.team.TeamDataset", lambda *a, **k: type("T", (), {"robot_names": ["yam1"]})())
    for name in ("chorus", "chorus_sn"):
        METHODS[name].train("three_robot_transport", tmp_path / "data", tmp_path / "out", 0, s.budget)
    assert set(seen) == {0.0, STATE_NOISE_TRIAL} and seen[0.0] == seen[STATE_NOISE_TRIAL]  # nothing else differs
    q4 = get_experiment("q4")
    assert "chorus_sn" in q4.methods and "chorus_sn" in get_experiment("q1").methods  # paired with CHORUS
    assert [g for g in q4.goals if "chorus_sn" in repr(g)] == []  # a labelled trial: no goal reads it


def test_reach_noise_collects_keys_and_refuses_apart_from_the_protocols_data(tmp_path: Path, monkeypatch) -> None:
    from chorus.errors import ChorusError
    from chorus.eval import harness
    from chorus.eval.methods import METHODS

    plain = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    noisy = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2, reach_noise=0.015)
    a, b = (harness.models_key(s, "handover", "chorus", 0) for s in (plain, noisy))
    assert "reach_noise" not in a  # every model cached before the setting existed keeps its key
    assert b.pop("reach_noise") == 0.015 and a == b  # otherwise the same model
    calls = []

    def fake_collect(task, episodes, root, **kw):
        calls.append((Path(root).name, kw["demonstrators"].reach_noise))
        Path(root).mkdir(parents=True)
        (Path(root) / "norm_stats.json").write_text("{}")

    monkeypatch.setattr("chorus.sim.collect.collect_with_stats", fake_collect)
    roots = [harness.ensure_data(s, "handover") for s in (plain, noisy, noisy)]
    assert roots[0] != roots[1] == roots[2] and roots[1].name.endswith("-noise0.015")
    assert calls == [(roots[0].name, 0.0), (roots[1].name, 0.015)]  # the second noisy call reuses the data
    # The reach-noise methods are CHORUS and w/o WS on the noisy data: the same models as the harness's
    # --reach-noise at their value, each keyed by the recipe it trains as.
    for trial, recipe in (("chorus_rn", "chorus"), ("wo_ws_rn", "wo_ws")):
        assert harness.models_key(plain, "handover", trial, 0) == harness.models_key(noisy, "handover", recipe, 0)
        assert harness.models_key(noisy, "handover", trial, 0) == harness.models_key(noisy, "handover", recipe, 0)
    assert harness.models_key(plain, "handover", "wo_ws", 0) != harness.models_key(plain, "handover", "chorus", 0)
    trained = []

    def fake_train(task, data, out, seed, budget):
        trained.append((Path(data).name, Path(out)))
        return {"yam": str(out)}

    for name in ("chorus", "chorus_rn"):
        monkeypatch.setitem(METHODS, name, dataclasses.replace(METHODS[name], train=fake_train))
    first = harness.ensure_models(noisy, "handover", "chorus", 0)
    assert harness.ensure_models(plain, "handover", "chorus_rn", 0) == first  # read back, not trained again
    assert len(trained) == 1 and trained[0][0].endswith("-noise0.015") and "chorus" in trained[0][1].parts
    with pytest.raises(ChorusError, match="reach noise"):
        harness.fill_cells(
            get_experiment("q2"), HarnessSettings(tmp_path / "r", tmp_path / "w", reach_noise=-1), EvalSettings()
        )


def test_wandering_wrists_collect_key_and_train_apart_from_the_protocols_data(tmp_path: Path, monkeypatch) -> None:
    """chorus_find_eq_ww is chorus_find_eq on demonstrations collected with wandering wrists: its own data
    (collected with the wander), its own key (the wander added, nothing else changed), and q1 runs it on
    handover only."""
    from chorus.eval import harness
    from chorus.eval.methods import METHODS, WRIST_WANDER_TRIAL

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    a, b = (harness.models_key(s, "handover", m, 0) for m in ("chorus_find_eq", "chorus_find_eq_ww"))
    assert "wrist_wander" not in a  # every model cached before the setting existed keeps its key
    assert b.pop("wrist_wander") == WRIST_WANDER_TRIAL == 0.02
    assert b.pop("method") == "chorus_find_eq_ww" and a.pop("method") == "chorus_find_eq" and a == b
    calls = []

    def fake_collect(task, episodes, root, **kw):
        d = kw["demonstrators"]
        calls.append((Path(root).name, d.reach_noise, d.wrist_wander, d.retry_share))
        Path(root).mkdir(parents=True)
        (Path(root) / "norm_stats.json").write_text("{}")

    monkeypatch.setattr("chorus.sim.collect.collect_with_stats", fake_collect)
    trained = []

    def fake_train(task, data, out, seed, budget):
        trained.append((Path(data).name, budget.base))
        return {"yam": str(out), "kinova": str(out)}

    for name in ("chorus_find_eq", "chorus_find_eq_ww"):
        monkeypatch.setitem(METHODS, name, dataclasses.replace(METHODS[name], train=fake_train))
        harness.ensure_models(s, "handover", name, 0)
    from chorus.sim.tasks import get_task

    rev = get_task("handover").revision
    plain, wander = (f"handover-demos2-rev{rev}{x}" for x in ("", "-wander0.02"))
    assert calls == [(plain, 0.0, 0.0, 0.0), (wander, 0.0, 0.02, 0.0)]
    assert [d for d, _ in trained] == [plain, wander] and trained[0][1] == trained[1][1]  # the same base
    q1 = get_experiment("q1")
    assert [t for t in q1.tasks if q1.runs(t, "chorus_find_eq_ww")] == ["handover"]
    assert [t for t in q1.tasks if q1.runs(t, "chorus_find_eq_wwf")] == ["handover"]
    # the floored one keys as the wandering one with the floor, and trains on the same data with it
    from chorus.eval.methods import FLOOR_TRIAL

    c = harness.models_key(s, "handover", "chorus_find_eq_wwf", 0)
    assert c.pop("min_spread") == FLOOR_TRIAL and c.pop("method") == "chorus_find_eq_wwf"
    assert c.pop("wrist_wander") == WRIST_WANDER_TRIAL
    assert b.pop("min_spread") != FLOOR_TRIAL and c == b
    assert harness.ensure_data(s, "handover", METHODS["chorus_find_eq_wwf"].demonstrators).name == wander
    # the retry trial keys as the floored one with its retry share, and collects data of its own with it
    from chorus.eval.methods import RETRY_SHARE_TRIAL

    r = harness.models_key(s, "handover", "chorus_find_eq_wwfr", 0)
    assert r.pop("retry_share") == RETRY_SHARE_TRIAL == 0.4 and r.pop("method") == "chorus_find_eq_wwfr"
    assert r == {**c, "min_spread": FLOOR_TRIAL, "wrist_wander": WRIST_WANDER_TRIAL}
    retried = harness.ensure_data(s, "handover", METHODS["chorus_find_eq_wwfr"].demonstrators)
    assert retried.name == f"{wander}-retry0.4" and calls[-1] == (retried.name, 0.0, 0.02, 0.4)
    # ... on tape_measure too, whose YAM and Kinova retry
    assert {t for t in q1.tasks if q1.runs(t, "chorus_find_eq_wwfr")} == {"handover", "tape_measure"}
    tape = harness.models_key(s, "tape_measure", "chorus_find_eq_wwfr", 0)
    assert tape["retry_share"] == RETRY_SHARE_TRIAL and tape["min_spread"] == FLOOR_TRIAL
    taped = harness.ensure_data(s, "tape_measure", METHODS["chorus_find_eq_wwfr"].demonstrators)
    assert taped.name.endswith("-wander0.02-retry0.4") and calls[-1] == (taped.name, 0.0, 0.02, 0.4)
    # CHORUS's own recipe on those demonstrations: the canonical key with the floor and the demonstrators
    k = harness.models_key(s, "handover", "chorus_wwfr", 0)
    canonical = harness.models_key(s, "handover", "chorus", 0)
    assert k.pop("method") == "chorus_wwfr" and canonical.pop("method") == "chorus"
    assert {x: k.pop(x) for x in ("min_spread", "wrist_wander", "retry_share")} == {
        "min_spread": FLOOR_TRIAL,
        "wrist_wander": WRIST_WANDER_TRIAL,
        "retry_share": RETRY_SHARE_TRIAL,
    }
    assert canonical.pop("min_spread") != FLOOR_TRIAL and k == canonical
    assert [t for t in q1.tasks if q1.runs(t, "chorus_wwfr")] == ["handover"]
    assert ("chorus_wwfr", "chorus") in get_experiment("q2").pairs


def test_the_retry_trials_pair_without_weight_sharing_trains_one_floored_policy_per_robot(
    tmp_path: Path, monkeypatch
) -> None:
    """wo_ws_find_wwfr is chorus_find_eq_wwfr's Q2 pair: the same data, base and floor (its key says so), one
    policy per robot, each trained with the floor (the per-robot trainer's own config sees it)."""
    from chorus.baselines import per_robot
    from chorus.eval import harness
    from chorus.eval.methods import FLOOR_TRIAL, METHODS

    s = HarnessSettings(tmp_path / "r", tmp_path / "w", demos=2)
    shared, pair, plain = (
        harness.models_key(s, "handover", m, 0) for m in ("chorus_find_eq_wwfr", "wo_ws_find_wwfr", "wo_ws_find")
    )
    for k in ("min_spread", "wrist_wander", "retry_share"):
        assert pair[k] == shared[k] and pair[k] != plain.get(k)
    assert pair["method_settings"]["base"] == shared["method_settings"]["base"]
    seen = []

    def fake_train(cfg):
        seen.append((cfg.exp_name, cfg.data.min_spread))
        return tmp_path / "run" / cfg.exp_name

    monkeypatch.setattr(per_robot, "train_to_completion", fake_train)
    monkeypatch.setattr(per_robot, "TeamDataset", lambda *a, **k: type("T", (), {"robot_names": ["yam", "kinova"]})())
    out = METHODS["wo_ws_find_wwfr"].train("handover", tmp_path / "data", tmp_path / "out", 0, s.budget)
    assert out["yam"] != out["kinova"] and [r for r, _ in seen] == ["yam", "kinova"]
    assert {f for _, f in seen} == {FLOOR_TRIAL}
    seen.clear()
    METHODS["wo_ws_find"].train("handover", tmp_path / "data", tmp_path / "out", 0, s.budget)
    assert {f for _, f in seen} == {plain["min_spread"]} != {FLOOR_TRIAL}
    assert ("chorus_find_eq_wwfr", "wo_ws_find_wwfr") in get_experiment("q2").pairs
    assert "wo_ws_find_wwfr" not in get_experiment("q1").methods  # a Q2 question only
