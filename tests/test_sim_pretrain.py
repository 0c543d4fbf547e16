"""The single-robot pretraining corpus: every skill for every embodiment, one LeRobot dataset each."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chorus.data.corpus import SoloCorpus, open_source
from chorus.data.lerobot_v3 import LeRobotV3Dataset
from chorus.data.tuples import TeamTupleDataset, TupleConfig, split_source
from chorus.errors import ChorusError
from chorus.sim.collect import LOOK_TARGET_NAMES
from chorus.sim.pretrain import COLOURS, EMBODIMENTS, FAMILIES, SoloTask, collect_pretrain
from chorus.sim.solo_scene import SoloScene
from chorus.sim.tasks import TaskConfig
from chorus.sim.team import SimTeam

TEAM_OBJECTS = ("basket", "book", "tape", "mat", "cloth0", "book2")


@pytest.mark.parametrize("family", FAMILIES)
def test_solo_scenes_hold_no_team_task_object(family: str) -> None:
    team = SimTeam(SoloTask("kinova", family, TaskConfig((32, 32))), seed=0)
    try:
        bodies = {team.model.body(i).name for i in range(team.model.nbody)}
        geoms = {team.model.geom(i).name for i in range(team.model.ngeom)}
        assert not (bodies | geoms) & set(TEAM_OBJECTS)
        assert list(team.handles) == ["kinova"]  # one robot, alone
    finally:
        team.close()


def test_instructions_and_placements_vary() -> None:
    texts, places = set(), set()
    for seed in range(6):
        task = SoloTask("arx", "pick_place", TaskConfig((32, 32)))
        team = SimTeam(task, seed=seed)
        texts.add(task.task_text)
        places.add(tuple(np.round(team.world.data.xpos[team.world.body_id("object")][:2], 3)))
        team.close()
    assert len(texts) >= 4 and len(places) == 6


def test_collect_pretrain_writes_one_dataset_per_embodiment(tmp_path: Path) -> None:
    counts = collect_pretrain(tmp_path / "pre", episodes_per_task=1, embodiments=("yam",), image_hw=(32, 32))
    assert all(counts["yam"][f] == 1 for f in FAMILIES)
    ds = LeRobotV3Dataset(tmp_path / "pre" / "yam")
    assert ds.num_episodes == len(FAMILIES) and ds.fps == 30
    tasks = [ds.episode(i).task for i in range(ds.num_episodes)]
    assert any(t.startswith("open the drawer") for t in tasks) and any(t.startswith("reach the") for t in tasks)
    # It is a corpus the trainer reads like a team: per-episode task texts in the prompts, its own stats.
    corpus = open_source(tmp_path / "pre")
    assert isinstance(corpus, SoloCorpus) and corpus.robot_names == ["yam"]
    tuples = TeamTupleDataset(corpus, config=TupleConfig(horizon=4))
    prompts = {tuples[i]["prompt"] for i in range(0, len(tuples), 7)}
    assert all(p.startswith("<YAM> you work alone Task: ") for p in prompts)
    assert {p.split("Task: ")[1] for p in prompts} <= set(tasks) and len(prompts) == len(FAMILIES)
    train, val = split_source(corpus, 0.25)
    assert sorted(train["yam"] + val["yam"]) == list(range(len(FAMILIES))) and len(val["yam"]) == 1
    # Every frame records what the robot has to find, in the frame of its own end-effector state.
    assert ds.env_state_names == list(LOOK_TARGET_NAMES)
    ee = slice(ds.state_names.index("ee_x"), ds.state_names.index("ee_z") + 1)
    for i, family in enumerate(FAMILIES):
        ep = ds.episode(i)
        verb = {"reach": "reach", "pick_place": "pick up", "push": "push", "drawer": "open"}[family]
        assert ep.env_state.shape == (ep.length, 3) and ep.task.startswith(verb)
        gap = np.linalg.norm(ep.state[:, ee] - ep.env_state, axis=1)
        assert gap.min() < 0.05 < gap[0], (family, gap.min(), gap[0])  # the hand gets there from afar
    lifted = ds.episode(FAMILIES.index("pick_place")).env_state[:, 2]
    assert lifted.max() - lifted[0] > 0.05  # the object's place, as it is carried


def test_drawer_opens_only_when_pulled() -> None:
    import mujoco

    task = SoloTask("yam", "drawer", TaskConfig((32, 32)))
    team = SimTeam(task, seed=0)
    try:
        w = team.world
        task.track(w)
        assert team.score() == 0.0
        w.data.qpos[w.model.joint("drawer").qposadr[0]] = 0.1
        mujoco.mj_forward(w.model, w.data)
        task.track(w)
        assert team.score() == 1.0
    finally:
        team.close()


def test_bad_names(tmp_path: Path) -> None:
    with pytest.raises(ChorusError, match="did you mean 'kinova'"):
        SoloTask("kinvoa", "reach")
    with pytest.raises(ChorusError, match="unknown pretraining task 'fly'"):
        SoloTask("yam", "fly")
    assert set(EMBODIMENTS) == {"kinova", "arx", "yam"}


def _pixels_of(team: SimTeam, robot: str, geom: str, hw: tuple[int, int] = (64, 64)) -> int:
    import mujoco

    seg = team.world.render(f"{robot}/top", *hw, segmentation=True)
    is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
    return int((is_geom & (seg[..., 0] == team.world.geom_id(geom))).sum())


def _first_rgba(team: SimTeam, geom: str) -> tuple[float, ...]:
    return tuple(np.round(team.model.geom_rgba[team.world.geom_id(geom)], 3))


@pytest.mark.parametrize("family", ["reach", "pick_place", "push"])
def test_a_harder_scene_keeps_the_object_and_adds_other_coloured_distractors(family: str) -> None:
    """Scale 2 makes the object to find ~4x the pixels in the head view, in the same place as the default
    scene of the same seed; each distractor is another colour than anything the instruction names, and
    stands apart from the object, its goal and a push's path."""
    for seed in (3, 4):
        plain, hard = SoloTask("arx", family), SoloTask("arx", family, scene=SoloScene(object_scale=2.0, distractors=2))
        teams = [SimTeam(t, seed=seed) for t in (plain, hard)]
        try:
            assert plain.task_text == hard.task_text
            geom = "target" if family == "reach" else "object"
            where = [t.world.data.geom_xpos[t.world.geom_id(geom)][:2].copy() for t in teams]
            np.testing.assert_allclose(where[0], where[1], atol=1e-6)
            assert _pixels_of(teams[1], "arx", geom) >= 3 * _pixels_of(teams[0], "arx", geom) > 0
            assert len(hard.layout.distractors) == 2 and not plain.layout.distractors
            named = {COLOURS[w] for w in hard.task_text.split() if w in COLOURS}
            named_rgba = {tuple(np.round([float(v) for v in c.split()], 3)) for c in named}
            for i, (colour, p) in enumerate(hard.layout.distractors):
                assert _first_rgba(teams[1], f"distractor{i}") not in named_rgba and COLOURS[colour] not in named
                assert _pixels_of(teams[1], "arx", f"distractor{i}") > 0  # the head camera sees it
                if family == "reach":
                    assert np.linalg.norm(p - hard.layout.target) >= 0.1 - 1e-9
                else:
                    lay = hard.layout
                    assert np.linalg.norm(p[:2] - np.array(lay.obj)) >= 0.09 - 1e-9
                    assert np.linalg.norm(p[:2] - np.array(lay.goal)) >= 0.09 - 1e-9
        finally:
            for t in teams:
                t.close()


def test_the_drawer_ignores_distractors_and_bad_scenes_are_refused() -> None:
    task = SoloTask("yam", "drawer", scene=SoloScene(distractors=3))
    team = SimTeam(task, seed=0)
    try:
        assert not any(team.model.geom(i).name.startswith("distractor") for i in range(team.model.ngeom))
    finally:
        team.close()
    with pytest.raises(ChorusError, match=r"object-scale must be within \[0.5, 2.5\]"):
        SoloScene(object_scale=4.0)
    with pytest.raises(ChorusError, match=r"distractors must be within \[0, 3\]"):
        SoloScene(distractors=-1)


def test_a_harder_corpus_records_its_scene(tmp_path: Path) -> None:
    scene = SoloScene(object_scale=1.5, distractors=1)
    counts = collect_pretrain(
        tmp_path / "pre", episodes_per_task=1, embodiments=("arx",), families=("reach",), image_hw=(32, 32), scene=scene
    )
    assert counts["arx"]["reach"] == 1
    assert SoloCorpus(tmp_path / "pre").scene == {"object_scale": 1.5, "distractors": 1, "colour_words": True}


@pytest.mark.parametrize("family", FAMILIES)
def test_instructions_without_colour_words_name_the_same_scene(family: str) -> None:
    plain, bare = SoloTask("kinova", family), SoloTask("kinova", family, scene=SoloScene(colour_words=False))
    teams = [SimTeam(t, seed=7) for t in (plain, bare)]
    try:
        assert not set(bare.task_text.split()) & set(COLOURS)
        assert set(plain.task_text.split()) & set(COLOURS)
        kept = [w for w in plain.task_text.split() if w not in COLOURS]
        assert bare.task_text.split() == kept  # only the colour words are gone
        np.testing.assert_array_equal(teams[0].world.data.qpos, teams[1].world.data.qpos)
    finally:
        for t in teams:
            t.close()
    with pytest.raises(ChorusError, match="distractors need colour words"):
        SoloScene(distractors=1, colour_words=False)
